//! Bin models: outer dimensions, wall style, the solids that make a bin, its top-edge annotation
//! and its outer mesh.
//!
//! Local frame (as the published annotations): origin at the bin's centre half-way up, z up out
//! of the opening, x along the longer side; the top rim lies at z = +height/2 and the outer top
//! edges span x in [-L/2, L/2], y in [-W/2, W/2].

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::primitives::Shape;

/// Outer (length, width, height) in mm of the 11 published bin models, ids 0..=10
/// (`shared/data/bin_catalog.json`).
pub const PUBLISHED_BIN_DIMS_MM: [[f64; 3]; 11] = [
    [599.57, 400.0, 135.625],
    [384.75, 285.112, 190.23],
    [710.328, 349.916, 320.796],
    [419.012, 332.668, 152.7004],
    [350.126, 259.738, 238.85],
    [600.0, 400.0, 217.5],
    [400.0, 300.0, 112.5],
    [472.0, 415.0, 96.0],
    [605.0, 405.0, 220.0],
    [570.0, 395.0, 220.0],
    [580.0, 400.0, 330.0],
];

/// Range of random bin lengths, mm.
pub const RANDOM_LENGTH_MM: (f64, f64) = (300.0, 800.0);
/// Range of random bin widths, mm.
pub const RANDOM_WIDTH_MM: (f64, f64) = (200.0, 500.0);
/// Range of random bin heights, mm.
pub const RANDOM_HEIGHT_MM: (f64, f64) = (80.0, 350.0);

/// The rim flange: a ledge around the outside just below the top edge.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Flange {
    /// How far the flange sticks out of the wall, mm.
    pub width_mm: f64,
    /// Its thickness, mm.
    pub thickness_mm: f64,
    /// Distance from the top edge down to the flange's upper face, mm.
    pub drop_mm: f64,
}

/// A bin model: outer dimensions at the rim plus its construction.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct BinModel {
    /// Model id (`bin_NNN`); 0..=10 are the published dimensions.
    pub id: u32,
    /// Outer length along local x at the top edge, mm.
    pub length_mm: f64,
    /// Outer width along local y at the top edge, mm.
    pub width_mm: f64,
    /// Full outer height, mm.
    pub height_mm: f64,
    /// Wall thickness, mm (3-10).
    pub wall_mm: f64,
    /// Floor thickness, mm.
    pub floor_mm: f64,
    /// Draft: walls lean outwards by this angle, degrees (0-4).
    pub draft_deg: f64,
    /// Radius of the rounded vertical outer corners, mm (0 = sharp).
    pub corner_radius_mm: f64,
    /// Optional rim flange.
    pub flange: Option<Flange>,
}

/// One solid of a scene in some parent frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Solid {
    /// Parent-from-solid pose (mm).
    pub pose: Isometry3<f64>,
    /// Shape in the solid's own frame.
    pub shape: Shape,
}

/// How bins are built: the probability and the range of each construction feature. The
/// default is the generator's (every dataset and the training stream); the stress sets of
/// `cargo xtask synth --stress` raise one feature each.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Construction {
    /// Probability that the walls are drafted.
    pub draft_probability: f64,
    /// Range of the draft of drafted walls, degrees.
    pub draft_deg: (f64, f64),
    /// Probability that the vertical outer corners are rounded.
    pub rounded_probability: f64,
    /// Range of the radius of rounded corners, mm; `None`: from the wall thickness to three
    /// times it, at most 30 mm.
    pub corner_radius_mm: Option<(f64, f64)>,
    /// Probability of a rim flange.
    pub flange_probability: f64,
    /// Range of the flange's width out of the wall, mm.
    pub flange_width_mm: (f64, f64),
}

impl Default for Construction {
    fn default() -> Self {
        Self {
            draft_probability: 0.6,
            draft_deg: (0.0, 4.0),
            rounded_probability: 0.5,
            corner_radius_mm: None,
            flange_probability: 0.5,
            flange_width_mm: (5.0, 25.0),
        }
    }
}

/// A value drawn from `[lo, hi)`, or `lo` when the range is empty (no panic on a degenerate
/// configuration).
fn draw(rng: &mut impl Rng, (lo, hi): (f64, f64)) -> f64 {
    if hi > lo {
        rng.random_range(lo..hi)
    } else {
        lo
    }
}

impl BinModel {
    /// A model with the given outer dimensions and a random construction drawn from `rng`.
    pub fn with_dims(id: u32, dims_mm: [f64; 3], rng: &mut impl Rng) -> Self {
        Self::built(id, dims_mm, &Construction::default(), rng)
    }

    /// A model with the given outer dimensions, its construction drawn from `rng` as `how`
    /// says. A corner radius is at most half the width, less the wall.
    pub fn built(id: u32, dims_mm: [f64; 3], how: &Construction, rng: &mut impl Rng) -> Self {
        let [length_mm, width_mm, height_mm] = dims_mm;
        let wall_mm: f64 = rng.random_range(3.0..10.0);
        let draft_deg = if rng.random_bool(how.draft_probability.clamp(0.0, 1.0)) {
            draw(rng, how.draft_deg)
        } else {
            0.0
        };
        let corner_radius_mm = if rng.random_bool(how.rounded_probability.clamp(0.0, 1.0)) {
            let range = how
                .corner_radius_mm
                .unwrap_or((wall_mm, (wall_mm * 3.0).max(wall_mm + 1.0).min(30.0)));
            draw(rng, range)
                .min(0.5 * length_mm.min(width_mm) - wall_mm)
                .max(0.0)
        } else {
            0.0
        };
        let flange = rng
            .random_bool(how.flange_probability.clamp(0.0, 1.0))
            .then(|| Flange {
                width_mm: draw(rng, how.flange_width_mm),
                thickness_mm: rng.random_range(3.0..8.0),
                drop_mm: rng.random_range(1.0..15.0_f64).min(height_mm * 0.2),
            });
        Self {
            id,
            length_mm,
            width_mm,
            height_mm,
            wall_mm,
            floor_mm: rng.random_range(3.0..12.0),
            draft_deg,
            corner_radius_mm,
            flange,
        }
    }

    /// Published model `id` (0..=10) with a random construction; `None` for other ids.
    pub fn published(id: u32, rng: &mut impl Rng) -> Option<Self> {
        Self::published_built(id, &Construction::default(), rng)
    }

    /// [`BinModel::published`], built as `how` says.
    pub fn published_built(id: u32, how: &Construction, rng: &mut impl Rng) -> Option<Self> {
        let dims = *PUBLISHED_BIN_DIMS_MM.get(id as usize)?;
        Some(Self::built(id, dims, how, rng))
    }

    /// A model with random outer dimensions (length >= width) and construction.
    pub fn random(id: u32, rng: &mut impl Rng) -> Self {
        Self::random_built(id, &Construction::default(), rng)
    }

    /// [`BinModel::random`], built as `how` says.
    pub fn random_built(id: u32, how: &Construction, rng: &mut impl Rng) -> Self {
        let a = rng.random_range(RANDOM_LENGTH_MM.0..RANDOM_LENGTH_MM.1);
        let b = rng.random_range(RANDOM_WIDTH_MM.0..RANDOM_WIDTH_MM.1);
        let h = rng.random_range(RANDOM_HEIGHT_MM.0..RANDOM_HEIGHT_MM.1);
        Self::built(id, [a.max(b), a.min(b), h], how, rng)
    }

    /// Outer (length, width, height), mm.
    pub fn dims_mm(&self) -> [f64; 3] {
        [self.length_mm, self.width_mm, self.height_mm]
    }

    /// How much each wall's outer face moves inwards from top to bottom, mm.
    fn draft_inset_mm(&self) -> f64 {
        self.height_mm * self.draft_deg.to_radians().tan()
    }

    /// The four top outer edges in the local frame, rows `x1 y1 z1 x2 y2 z2` in the published
    /// order: the long edge at y = +W/2, the long edge at y = -W/2, the short edge at x = -L/2,
    /// the short edge at x = +L/2, each running from the negative to the positive end.
    pub fn top_edges_local_mm(&self) -> [[f64; 6]; 4] {
        let (l, w, z) = (
            self.length_mm / 2.0,
            self.width_mm / 2.0,
            self.height_mm / 2.0,
        );
        [
            [-l, w, z, l, w, z],
            [-l, -w, z, l, -w, z],
            [-l, -w, z, -l, w, z],
            [l, -w, z, l, w, z],
        ]
    }

    /// The solids of the bin in its local frame: floor, four (drafted) walls, optional corner
    /// posts (rounded corners) and flange strips. Exact under ray casting, no tessellation.
    pub fn solids(&self) -> Vec<Solid> {
        let (l2, w2, h2) = (
            self.length_mm / 2.0,
            self.width_mm / 2.0,
            self.height_mm / 2.0,
        );
        let t = self.wall_mm;
        let inset = self.draft_inset_mm();
        let draft = self.draft_deg.to_radians();
        let r = self.corner_radius_mm;
        let mut out = Vec::with_capacity(13);
        out.push(Solid {
            pose: Isometry3::from_parts(
                Translation3::new(0.0, 0.0, -h2 + self.floor_mm / 2.0),
                UnitQuaternion::identity(),
            ),
            shape: cuboid(l2 - inset, w2 - inset, self.floor_mm / 2.0),
        });
        let slant_half = h2 / draft.cos();
        // Walls: a box whose outer face passes through the top outer edge and leans in by the
        // draft towards the floor. `dir` is the wall's outward normal direction at zero draft.
        for (dir, along_half, across_half) in [
            (Vector3::<f64>::new(0.0, 1.0, 0.0), l2 - r, w2),
            (Vector3::new(0.0, -1.0, 0.0), l2 - r, w2),
            (Vector3::new(1.0, 0.0, 0.0), w2 - r, l2),
            (Vector3::new(-1.0, 0.0, 0.0), w2 - r, l2),
        ] {
            // Yaw turning local +y (box thickness axis) onto `dir`.
            let yaw = (-dir.x).atan2(dir.y);
            let rot = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw)
                * UnitQuaternion::from_euler_angles(-draft, 0.0, 0.0);
            // Mid-point of the outer face, then half a wall inwards along the face normal.
            let outer_mid = dir * (across_half - inset / 2.0);
            let normal = rot * Vector3::new(0.0, 1.0, 0.0);
            let centre = outer_mid - normal * (t / 2.0);
            out.push(Solid {
                pose: Isometry3::from_parts(Translation3::from(centre), rot),
                shape: cuboid(along_half.max(1.0), t / 2.0, slant_half),
            });
        }
        if r > 0.0 {
            for (sx, sy) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
                let top = Vector3::new(sx * (l2 - r), sy * (w2 - r), h2);
                let bottom = Vector3::new(sx * (l2 - inset - r), sy * (w2 - inset - r), -h2);
                let axis = top - bottom;
                let rot = UnitQuaternion::rotation_between(&Vector3::z(), &axis)
                    .unwrap_or_else(UnitQuaternion::identity);
                out.push(Solid {
                    pose: Isometry3::from_parts(Translation3::from((top + bottom) / 2.0), rot),
                    shape: Shape::Cylinder {
                        radius_mm: r as f32,
                        half_length_mm: (axis.norm() / 2.0) as f32,
                    },
                });
            }
        }
        if let Some(f) = self.flange {
            let zc = h2 - f.drop_mm - f.thickness_mm / 2.0;
            // Outer face position at the flange's height.
            let out_at = (f.drop_mm / self.height_mm) * inset;
            let fl = l2 - out_at;
            let fw = w2 - out_at;
            for (cx, cy, hx, hy) in [
                (
                    0.0,
                    fw + f.width_mm / 2.0,
                    fl + f.width_mm,
                    f.width_mm / 2.0,
                ),
                (
                    0.0,
                    -(fw + f.width_mm / 2.0),
                    fl + f.width_mm,
                    f.width_mm / 2.0,
                ),
                (fl + f.width_mm / 2.0, 0.0, f.width_mm / 2.0, fw),
                (-(fl + f.width_mm / 2.0), 0.0, f.width_mm / 2.0, fw),
            ] {
                out.push(Solid {
                    pose: Isometry3::from_parts(
                        Translation3::new(cx, cy, zc),
                        UnitQuaternion::identity(),
                    ),
                    shape: cuboid(hx, hy, f.thickness_mm / 2.0),
                });
            }
        }
        out
    }

    /// The inner floor area usable for clutter: half extents (x, y) and the floor top z, mm.
    pub fn inner_floor_mm(&self) -> (f64, f64, f64) {
        let inset = self.draft_inset_mm();
        let m = self.wall_mm + self.corner_radius_mm * 0.3;
        (
            (self.length_mm / 2.0 - inset - m).max(5.0),
            (self.width_mm / 2.0 - inset - m).max(5.0),
            -self.height_mm / 2.0 + self.floor_mm,
        )
    }

    /// The outer shell as triangles (open top): the floor and four drafted sides, local frame,
    /// mm; each triangle `[v0, v1, v2]` counter-clockwise seen from outside.
    pub fn outer_mesh_mm(&self) -> Vec<[[f32; 3]; 3]> {
        let (l2, w2, h2) = (
            self.length_mm / 2.0,
            self.width_mm / 2.0,
            self.height_mm / 2.0,
        );
        let inset = self.draft_inset_mm();
        let top = [[-l2, -w2], [l2, -w2], [l2, w2], [-l2, w2]];
        let bl = l2 - inset;
        let bw = w2 - inset;
        let bottom = [[-bl, -bw], [bl, -bw], [bl, bw], [-bl, bw]];
        let v = |xy: [f64; 2], z: f64| [xy[0] as f32, xy[1] as f32, z as f32];
        let mut tris = Vec::with_capacity(10);
        // Floor, seen from below (normal -z).
        tris.push([v(bottom[0], -h2), v(bottom[2], -h2), v(bottom[1], -h2)]);
        tris.push([v(bottom[0], -h2), v(bottom[3], -h2), v(bottom[2], -h2)]);
        for i in 0..4 {
            let j = (i + 1) % 4;
            tris.push([v(bottom[i], -h2), v(bottom[j], -h2), v(top[j], h2)]);
            tris.push([v(bottom[i], -h2), v(top[j], h2), v(top[i], h2)]);
        }
        tris
    }
}

fn cuboid(hx: f64, hy: f64, hz: f64) -> Shape {
    Shape::Cuboid {
        half_mm: [hx as f32, hy as f32, hz as f32],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn construction_features_follow_their_configuration() {
        let how = Construction {
            draft_probability: 1.0,
            draft_deg: (2.0, 5.0),
            rounded_probability: 1.0,
            corner_radius_mm: Some((20.0, 40.0)),
            flange_probability: 1.0,
            flange_width_mm: (5.0, 30.0),
        };
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for i in 0..200 {
            let m = BinModel::random_built(i, &how, &mut rng);
            assert!((2.0..5.0).contains(&m.draft_deg), "{m:?}");
            assert!((20.0..40.0).contains(&m.corner_radius_mm), "{m:?}");
            let f = m.flange.unwrap();
            assert!((5.0..30.0).contains(&f.width_mm), "{m:?}");
        }
        // None of them: plain bins.
        let plain = Construction {
            draft_probability: 0.0,
            rounded_probability: 0.0,
            flange_probability: 0.0,
            ..Construction::default()
        };
        for i in 0..50 {
            let m = BinModel::random_built(i, &plain, &mut rng);
            assert_eq!(
                (m.draft_deg, m.corner_radius_mm, m.flange),
                (0.0, 0.0, None)
            );
        }
        // A corner radius never exceeds what the top can hold, an empty range is its low end.
        let huge = Construction {
            corner_radius_mm: Some((500.0, 500.0)),
            rounded_probability: 1.0,
            ..Construction::default()
        };
        let m = BinModel::built(1, [300.0, 200.0, 100.0], &huge, &mut rng);
        assert!(m.corner_radius_mm <= 100.0 - m.wall_mm && m.corner_radius_mm > 0.0);
    }

    #[test]
    fn the_default_construction_draws_as_before() {
        // Every dataset and the training stream depend on these draws: a model from a fixed
        // seed, pinned (the values of the generator before `Construction` existed).
        let m = BinModel::with_dims(5, [500.0, 300.0, 200.0], &mut ChaCha8Rng::seed_from_u64(15));
        let f = m.flange.unwrap();
        let got = [
            m.wall_mm,
            m.floor_mm,
            m.draft_deg,
            m.corner_radius_mm,
            f.width_mm,
            f.thickness_mm,
            f.drop_mm,
        ];
        let want = [
            8.555361798860478,
            8.771397378550873,
            1.3362819652075855,
            14.857520754474258,
            17.407890845147737,
            3.5187408922126147,
            7.420989425333223,
        ];
        assert_eq!(got, want);
    }

    #[test]
    fn published_edges_match_the_catalog_convention() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let m = BinModel::published(0, &mut rng).unwrap();
        let e = m.top_edges_local_mm();
        assert_eq!(e[0], [-299.785, 200.0, 67.8125, 299.785, 200.0, 67.8125]);
        assert_eq!(e[2], [-299.785, -200.0, 67.8125, -299.785, 200.0, 67.8125]);
        assert!(BinModel::published(11, &mut rng).is_none());
    }

    #[test]
    fn random_models_respect_ranges() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for i in 0..200 {
            let m = BinModel::random(11 + i, &mut rng);
            assert!(m.length_mm >= m.width_mm);
            assert!((200.0..800.0).contains(&m.length_mm) && (200.0..500.0).contains(&m.width_mm));
            assert!((80.0..350.0).contains(&m.height_mm));
            assert!((3.0..10.0).contains(&m.wall_mm) && (0.0..4.0).contains(&m.draft_deg));
        }
    }

    #[test]
    fn wall_outer_faces_touch_the_top_edges() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut m = BinModel::random(20, &mut rng);
        m.draft_deg = 3.0;
        m.corner_radius_mm = 0.0;
        let solids = m.solids();
        // Solid 1 is the +y wall: its top outer edge mid-point must be (0, W/2, H/2).
        let s = solids[1];
        let Shape::Cuboid { half_mm } = s.shape else {
            panic!("wall is a cuboid")
        };
        let p = s.pose * nalgebra::Point3::new(0.0, half_mm[1] as f64, half_mm[2] as f64);
        assert!((p.y - m.width_mm / 2.0).abs() < 1e-3, "{p}");
        assert!((p.z - m.height_mm / 2.0).abs() < 1e-3, "{p}");
        // The -x wall: top outer edge at x = -L/2.
        let s = solids[4];
        let Shape::Cuboid { half_mm } = s.shape else {
            panic!("wall is a cuboid")
        };
        let p = s.pose * nalgebra::Point3::new(0.0, half_mm[1] as f64, half_mm[2] as f64);
        assert!((p.x + m.length_mm / 2.0).abs() < 1e-3 && (p.z - m.height_mm / 2.0).abs() < 1e-3);
    }

    #[test]
    fn outer_mesh_spans_the_outer_box() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let m = BinModel::random(30, &mut rng);
        let tris = m.outer_mesh_mm();
        assert_eq!(tris.len(), 10);
        let max_x = tris.iter().flatten().map(|v| v[0]).fold(f32::MIN, f32::max);
        let max_z = tris.iter().flatten().map(|v| v[2]).fold(f32::MIN, f32::max);
        assert!((max_x as f64 - m.length_mm / 2.0).abs() < 1e-3);
        assert!((max_z as f64 - m.height_mm / 2.0).abs() < 1e-3);
    }
}
