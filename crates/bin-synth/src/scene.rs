//! Random scenes: a support, one bin with clutter inside, distractors around it (world frame:
//! z up, the floor is z = 0, mm).

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::bin_model::{BinModel, Solid};
use crate::primitives::Shape;

/// Ranges of the scene content.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SceneConfig {
    /// Probability that the bin stands on a pallet or table instead of the floor.
    pub support_probability: f64,
    /// Largest tilt of the bin away from upright, degrees.
    pub max_bin_tilt_deg: f64,
    /// Largest number of clutter objects inside the bin.
    pub max_clutter: u32,
    /// Probability that a clutter object is taller than the rim.
    pub tall_clutter_probability: f64,
    /// Largest number of distractor objects around the bin.
    pub max_distractors: u32,
    /// Probability that a distractor is a (partial) second bin.
    pub distractor_bin_probability: f64,
}

impl Default for SceneConfig {
    fn default() -> Self {
        Self {
            support_probability: 0.3,
            max_bin_tilt_deg: 5.0,
            max_clutter: 12,
            tall_clutter_probability: 0.15,
            max_distractors: 4,
            distractor_bin_probability: 0.3,
        }
    }
}

/// A sampled scene in the world frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    /// The bin model.
    pub bin: BinModel,
    /// World-from-bin pose (bin local frame as in [`BinModel`]), mm.
    pub world_from_bin: Isometry3<f64>,
    /// Everything else that is solid (support, clutter, distractors), world frame. The floor
    /// plane z = 0 is implicit.
    pub others: Vec<Solid>,
    /// Height of the surface the bin stands on, mm (0 = floor).
    pub support_top_mm: f64,
}

impl Scene {
    /// Samples a scene around `bin`.
    pub fn sample(bin: BinModel, cfg: &SceneConfig, rng: &mut impl Rng) -> Self {
        let mut others = Vec::new();
        let [l, w, h] = bin.dims_mm();
        let half_diag = 0.5 * (l * l + w * w).sqrt();
        let mut support_top_mm = 0.0;
        let mut support_half = [0.0, 0.0];
        if rng.random_bool(cfg.support_probability.clamp(0.0, 1.0)) {
            let (hx, hy, top) = if rng.random_bool(0.5) {
                // A pallet: 1200 x 800 x 144 (or turned) as a solid block.
                let (a, b) = (600.0_f64.max(l / 2.0 + 30.0), 400.0_f64.max(w / 2.0 + 30.0));
                (a, b, 144.0)
            } else {
                (
                    l / 2.0 + rng.random_range(50.0..400.0),
                    w / 2.0 + rng.random_range(50.0..400.0),
                    rng.random_range(300.0..800.0),
                )
            };
            support_top_mm = top;
            support_half = [hx, hy];
            others.push(Solid {
                pose: Isometry3::from_parts(
                    Translation3::new(0.0, 0.0, top / 2.0),
                    UnitQuaternion::from_euler_angles(0.0, 0.0, rng.random_range(-0.3..0.3)),
                ),
                shape: Shape::Cuboid {
                    half_mm: [hx as f32, hy as f32, (top / 2.0) as f32],
                },
            });
        }
        let yaw = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
        let tilt = rng
            .random_range(0.0..cfg.max_bin_tilt_deg.max(1e-6))
            .to_radians();
        let tilt_dir = rng.random_range(0.0..std::f64::consts::TAU);
        let tilt_axis = Vector3::new(tilt_dir.cos(), tilt_dir.sin(), 0.0);
        let tilt_rot =
            UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(tilt_axis), tilt);
        let rot = tilt_rot * UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
        // Lift so that the lowest bottom corner touches the support.
        let lift = h / 2.0 * tilt.cos() + half_diag * tilt.sin();
        let world_from_bin = Isometry3::from_parts(
            Translation3::new(
                rng.random_range(-100.0..100.0),
                rng.random_range(-100.0..100.0),
                support_top_mm + lift,
            ),
            rot,
        );

        let (ix, iy, floor_z) = bin.inner_floor_mm();
        let n_clutter = rng.random_range(0..=cfg.max_clutter);
        for _ in 0..n_clutter {
            let tall = rng.random_bool(cfg.tall_clutter_probability.clamp(0.0, 1.0));
            let max_h = if tall {
                h * 1.4
            } else {
                (h - bin.floor_mm) * 0.9
            };
            let ht = rng.random_range(15.0..max_h.max(16.0));
            let local = if rng.random_bool(0.6) {
                let sx = rng.random_range(15.0..(ix * 0.8).max(16.0));
                let sy = rng.random_range(15.0..(iy * 0.8).max(16.0));
                let cx = rng.random_range(-(ix - sx / 2.0).max(0.0)..=(ix - sx / 2.0).max(0.0));
                let cy = rng.random_range(-(iy - sy / 2.0).max(0.0)..=(iy - sy / 2.0).max(0.0));
                Solid {
                    pose: Isometry3::from_parts(
                        Translation3::new(cx, cy, floor_z + ht / 2.0),
                        UnitQuaternion::from_euler_angles(0.0, 0.0, rng.random_range(-0.5..0.5)),
                    ),
                    shape: Shape::Cuboid {
                        half_mm: [(sx / 2.0) as f32, (sy / 2.0) as f32, (ht / 2.0) as f32],
                    },
                }
            } else {
                let r = rng.random_range(10.0..(ix.min(iy) * 0.5).max(11.0));
                let cx = rng.random_range(-(ix - r).max(0.0)..=(ix - r).max(0.0));
                let cy = rng.random_range(-(iy - r).max(0.0)..=(iy - r).max(0.0));
                if rng.random_bool(0.7) {
                    Solid {
                        pose: Isometry3::from_parts(
                            Translation3::new(cx, cy, floor_z + ht / 2.0),
                            UnitQuaternion::identity(),
                        ),
                        shape: Shape::Cylinder {
                            radius_mm: r as f32,
                            half_length_mm: (ht / 2.0) as f32,
                        },
                    }
                } else {
                    // Lying on its side.
                    let len = rng.random_range(20.0..(2.0 * ix.min(iy)).max(21.0));
                    Solid {
                        pose: Isometry3::from_parts(
                            Translation3::new(cx, cy, floor_z + r),
                            UnitQuaternion::from_euler_angles(
                                std::f64::consts::FRAC_PI_2,
                                0.0,
                                rng.random_range(-3.0..3.0),
                            ),
                        ),
                        shape: Shape::Cylinder {
                            radius_mm: r as f32,
                            half_length_mm: (len / 2.0) as f32,
                        },
                    }
                }
            };
            others.push(Solid {
                pose: world_from_bin * local.pose,
                shape: local.shape,
            });
        }

        let n_dis = rng.random_range(0..=cfg.max_distractors);
        let centre = world_from_bin.translation.vector;
        for _ in 0..n_dis {
            let ang = rng.random_range(0.0..std::f64::consts::TAU);
            if rng.random_bool(cfg.distractor_bin_probability.clamp(0.0, 1.0)) {
                let other = BinModel::random(u32::MAX, rng);
                let od = 0.5 * (other.length_mm.powi(2) + other.width_mm.powi(2)).sqrt();
                let dist = half_diag + od + rng.random_range(30.0..400.0);
                let pos = Vector3::new(
                    centre.x + dist * ang.cos(),
                    centre.y + dist * ang.sin(),
                    0.0,
                );
                let base = base_height(pos, support_top_mm, support_half);
                let pose = Isometry3::from_parts(
                    Translation3::new(pos.x, pos.y, base + other.height_mm / 2.0),
                    UnitQuaternion::from_euler_angles(0.0, 0.0, rng.random_range(-3.2..3.2)),
                );
                others.extend(other.solids().into_iter().map(|s| Solid {
                    pose: pose * s.pose,
                    shape: s.shape,
                }));
            } else {
                let size = rng.random_range(40.0..300.0);
                let ht = rng.random_range(30.0..400.0);
                let dist = half_diag + size + rng.random_range(20.0..500.0);
                let pos = Vector3::new(
                    centre.x + dist * ang.cos(),
                    centre.y + dist * ang.sin(),
                    0.0,
                );
                let base = base_height(pos, support_top_mm, support_half);
                let shape = if rng.random_bool(0.6) {
                    Shape::Cuboid {
                        half_mm: [
                            (size / 2.0) as f32,
                            (rng.random_range(0.3..1.0) * size / 2.0) as f32,
                            (ht / 2.0) as f32,
                        ],
                    }
                } else {
                    Shape::Cylinder {
                        radius_mm: (size / 2.0) as f32,
                        half_length_mm: (ht / 2.0) as f32,
                    }
                };
                others.push(Solid {
                    pose: Isometry3::from_parts(
                        Translation3::new(pos.x, pos.y, base + ht / 2.0),
                        UnitQuaternion::from_euler_angles(0.0, 0.0, rng.random_range(-3.2..3.2)),
                    ),
                    shape,
                });
            }
        }
        Self {
            bin,
            world_from_bin,
            others,
            support_top_mm,
        }
    }

    /// The centre of the bin's top rim in the world frame, mm.
    pub fn rim_centre_world(&self) -> Point3<f64> {
        self.world_from_bin * Point3::new(0.0, 0.0, self.bin.height_mm / 2.0)
    }
}

fn base_height(pos: Vector3<f64>, support_top: f64, support_half: [f64; 2]) -> f64 {
    if pos.x.abs() < support_half[0] && pos.y.abs() < support_half[1] {
        support_top
    } else {
        0.0
    }
}
