//! Ray casting with a screen-space tile grid.
//!
//! Each primitive's bounding box is projected into the view once; a grid of `TILE_PX` x
//! `TILE_PX` pixel tiles lists the primitives whose projected rectangle overlaps it. A ray only
//! tests the primitives of its tile (plus the unbounded floor), so the cost per ray depends on
//! the local depth complexity, not on the number of objects. The same structure, built from the
//! projector's centre, answers the shadow queries.

use crate::primitives::{sub, Hit, Primitive, V3};

/// Tile edge, px.
pub const TILE_PX: u32 = 8;

/// Nearest plane in front of a view below which projected bounds are not trusted, mm.
const NEAR_MM: f32 = 1.0;

/// A pinhole view (camera or projector), axes parallel to the camera frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct View {
    /// Centre of projection in the camera frame, mm.
    pub origin: V3,
    /// Focal length x, px.
    pub fx: f32,
    /// Focal length y, px.
    pub fy: f32,
    /// Principal point x, px.
    pub cx: f32,
    /// Principal point y, px.
    pub cy: f32,
    /// Image width, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
}

impl View {
    /// Pixel coordinates of a camera-frame point, `None` behind the view.
    #[inline]
    pub fn project(&self, p: V3) -> Option<[f32; 2]> {
        let q = sub(p, self.origin);
        if q[2] <= NEAR_MM {
            return None;
        }
        Some([
            self.fx * q[0] / q[2] + self.cx,
            self.fy * q[1] / q[2] + self.cy,
        ])
    }
}

/// Candidate lists per tile for one view.
#[derive(Clone, Debug)]
pub struct TileGrid {
    view: View,
    tiles_x: u32,
    tiles_y: u32,
    offsets: Vec<u32>,
    items: Vec<u16>,
    unbounded: Vec<u16>,
}

impl TileGrid {
    /// Builds the grid of `prims` seen from `view`; primitives for which `include` is false are left out.
    pub fn build(view: View, prims: &[Primitive], include: impl Fn(usize) -> bool) -> Self {
        let tiles_x = view.width.div_ceil(TILE_PX).max(1);
        let tiles_y = view.height.div_ceil(TILE_PX).max(1);
        let n_tiles = (tiles_x * tiles_y) as usize;
        let mut rects: Vec<(u16, [u32; 4])> = Vec::with_capacity(prims.len());
        let mut unbounded = Vec::new();
        for (i, p) in prims.iter().enumerate() {
            if !include(i) {
                continue;
            }
            let Some(corners) = p.bounding_corners() else {
                unbounded.push(i as u16);
                continue;
            };
            let mut lo = [f32::INFINITY; 2];
            let mut hi = [f32::NEG_INFINITY; 2];
            let mut behind = false;
            for c in corners {
                match view.project(c) {
                    Some(uv) => {
                        lo = [lo[0].min(uv[0]), lo[1].min(uv[1])];
                        hi = [hi[0].max(uv[0]), hi[1].max(uv[1])];
                    }
                    None => behind = true,
                }
            }
            let rect = if behind {
                // Straddles the view's plane: only trust "entirely behind".
                if corners.iter().all(|c| c[2] - view.origin[2] <= NEAR_MM) {
                    continue;
                }
                [0, 0, tiles_x - 1, tiles_y - 1]
            } else {
                // One pixel of margin for rays through pixel centres near the border.
                // Same tile rule as `candidates`, two pixels of margin against rounding.
                let to_tile = |x: f32| ((x.clamp(-1e6, 1e6) + 0.5) / TILE_PX as f32).floor() as i64;
                let x0 = to_tile(lo[0] - 2.0);
                let y0 = to_tile(lo[1] - 2.0);
                let x1 = to_tile(hi[0] + 2.0);
                let y1 = to_tile(hi[1] + 2.0);
                if x1 < 0 || y1 < 0 || x0 >= tiles_x as i64 || y0 >= tiles_y as i64 {
                    continue;
                }
                [
                    x0.clamp(0, tiles_x as i64 - 1) as u32,
                    y0.clamp(0, tiles_y as i64 - 1) as u32,
                    x1.clamp(0, tiles_x as i64 - 1) as u32,
                    y1.clamp(0, tiles_y as i64 - 1) as u32,
                ]
            };
            rects.push((i as u16, rect));
        }
        let mut counts = vec![0u32; n_tiles + 1];
        for (_, r) in &rects {
            for ty in r[1]..=r[3] {
                for tx in r[0]..=r[2] {
                    counts[(ty * tiles_x + tx) as usize + 1] += 1;
                }
            }
        }
        for i in 1..counts.len() {
            counts[i] += counts[i - 1];
        }
        let offsets = counts;
        let mut fill = offsets.clone();
        let mut items = vec![0u16; offsets[n_tiles] as usize];
        for (id, r) in &rects {
            for ty in r[1]..=r[3] {
                for tx in r[0]..=r[2] {
                    let slot = &mut fill[(ty * tiles_x + tx) as usize];
                    items[*slot as usize] = *id;
                    *slot += 1;
                }
            }
        }
        Self {
            view,
            tiles_x,
            tiles_y,
            offsets,
            items,
            unbounded,
        }
    }

    /// The view the grid was built for.
    pub fn view(&self) -> &View {
        &self.view
    }

    /// Candidate primitives for the pixel at (u, v) (view pixel coordinates); empty slice
    /// outside the image.
    #[inline]
    pub fn candidates(&self, u: f32, v: f32) -> &[u16] {
        if !(u >= -0.5 && v >= -0.5) {
            return &[];
        }
        let tx = ((u + 0.5) / TILE_PX as f32) as u32;
        let ty = ((v + 0.5) / TILE_PX as f32) as u32;
        if tx >= self.tiles_x || ty >= self.tiles_y {
            return &[];
        }
        let t = (ty * self.tiles_x + tx) as usize;
        match (self.offsets.get(t), self.offsets.get(t + 1)) {
            (Some(&a), Some(&b)) => self.items.get(a as usize..b as usize).unwrap_or(&[]),
            _ => &[],
        }
    }

    /// Primitives without bounds (planes), tested by every ray.
    #[inline]
    pub fn unbounded(&self) -> &[u16] {
        &self.unbounded
    }

    /// Mean number of candidates per tile (a measure of the work per ray).
    pub fn mean_candidates(&self) -> f64 {
        let n = (self.tiles_x * self.tiles_y) as f64;
        self.items.len() as f64 / n + self.unbounded.len() as f64
    }
}

/// A nearest hit with the primitive's index.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SceneHit {
    /// The hit.
    pub hit: Hit,
    /// Index of the primitive that was hit.
    pub prim: u16,
}

/// The camera-frame scene plus grids for the camera and the projector.
#[derive(Clone, Debug)]
pub struct Tracer {
    /// Camera-frame primitives.
    pub prims: Vec<Primitive>,
    /// Grid seen from the camera (origin at 0).
    pub camera_grid: TileGrid,
    /// Grid seen from the projector (planes left out: nothing stands below the floor).
    pub projector_grid: TileGrid,
}

impl Tracer {
    /// Builds both grids.
    pub fn new(prims: Vec<Primitive>, camera: View, projector: View) -> Self {
        let camera_grid = TileGrid::build(camera, &prims, |_| true);
        let projector_grid = TileGrid::build(projector, &prims, |_| true);
        Self {
            prims,
            camera_grid,
            projector_grid,
        }
    }

    /// Nearest hit of the camera ray through view pixel (u, v) with direction `d`
    /// (`d = ((u - cx)/fx, (v - cy)/fy, 1)`).
    #[inline]
    pub fn cast_camera(&self, u: f32, v: f32, d: V3) -> Option<SceneHit> {
        let o = [0.0; 3];
        let mut best: Option<SceneHit> = None;
        let mut t_max = f32::INFINITY;
        let cands = self.camera_grid.candidates(u, v);
        for &i in cands.iter().chain(self.camera_grid.unbounded()) {
            if let Some(p) = self.prims.get(i as usize) {
                if let Some(hit) = p.intersect(o, d, 0.0, t_max) {
                    t_max = hit.t;
                    best = Some(SceneHit { hit, prim: i });
                }
            }
        }
        best
    }

    /// Whether the projector illuminates camera-frame point `p` on primitive `prim` with outward
    /// normal `n`: the point must face the projector, lie in its image and no other primitive may
    /// cross the segment between them.
    #[inline]
    pub fn lit_by_projector(&self, p: V3, n: V3, prim: u16) -> bool {
        let view = self.projector_grid.view();
        let to_proj = sub(view.origin, p);
        if crate::primitives::dot(to_proj, n) <= 0.0 {
            return false;
        }
        let Some(uv) = view.project(p) else {
            return false;
        };
        if uv[0] < -0.5
            || uv[1] < -0.5
            || uv[0] >= view.width as f32 - 0.5
            || uv[1] >= view.height as f32 - 0.5
        {
            return false;
        }
        let d = sub(p, view.origin);
        let len = crate::primitives::dot(d, d).sqrt().max(1e-3);
        // Stop half a millimetre short of the surface so the point cannot shadow itself.
        let t_max = 1.0 - 0.5 / len;
        for &i in self.projector_grid.candidates(uv[0], uv[1]) {
            if i == prim {
                continue;
            }
            if let Some(q) = self.prims.get(i as usize) {
                if q.intersect(view.origin, d, 1e-4, t_max).is_some() {
                    return false;
                }
            }
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::primitives::{Frame, Shape};

    fn view(w: u32, h: u32) -> View {
        View {
            origin: [0.0; 3],
            fx: 100.0,
            fy: 100.0,
            cx: (w as f32 - 1.0) / 2.0,
            cy: (h as f32 - 1.0) / 2.0,
            width: w,
            height: h,
        }
    }

    fn cube(c: V3, h: f32) -> Primitive {
        Primitive {
            frame: Frame {
                origin: c,
                axes: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            },
            shape: Shape::Cuboid { half_mm: [h; 3] },
        }
    }

    #[test]
    fn grid_matches_brute_force() {
        let prims: Vec<Primitive> = (0..40)
            .map(|i| {
                let f = i as f32;
                cube(
                    [
                        (f * 37.0) % 600.0 - 300.0,
                        (f * 53.0) % 400.0 - 200.0,
                        800.0 + (f * 13.0) % 300.0,
                    ],
                    20.0 + (f * 7.0) % 40.0,
                )
            })
            .collect();
        let v = view(64, 48);
        let tracer = Tracer::new(prims.clone(), v, v);
        let mut hits = 0;
        for y in 0..48 {
            for x in 0..64 {
                let d = [(x as f32 - v.cx) / v.fx, (y as f32 - v.cy) / v.fy, 1.0];
                let fast = tracer.cast_camera(x as f32, y as f32, d).map(|h| h.hit.t);
                let slow = prims
                    .iter()
                    .filter_map(|p| p.intersect([0.0; 3], d, 0.0, f32::INFINITY))
                    .map(|h| h.t)
                    .fold(None, |a: Option<f32>, t| Some(a.map_or(t, |a| a.min(t))));
                assert_eq!(fast, slow, "pixel {x},{y}");
                hits += fast.is_some() as u32;
            }
        }
        assert!(hits > 100);
        assert!(tracer.camera_grid.mean_candidates() < 40.0);
    }

    #[test]
    fn occluder_casts_a_shadow() {
        let back = cube([0.0, 0.0, 1000.0], 100.0);
        let front = cube([-30.0, 0.0, 700.0], 20.0);
        let cam = view(64, 48);
        let mut proj = cam;
        proj.origin = [-200.0, 0.0, 0.0];
        let tracer = Tracer::new(vec![back, front], cam, proj);
        // The point on the back face on the line from the projector through the occluder.
        let q = [-200.0 + (-30.0 + 200.0) * 900.0 / 700.0, 0.0, 900.0];
        assert!(!tracer.lit_by_projector(q, [0.0, 0.0, -1.0], 0));
        assert!(tracer.lit_by_projector([80.0, 0.0, 900.0], [0.0, 0.0, -1.0], 0));
        // A face turned away from the projector is dark.
        assert!(!tracer.lit_by_projector([80.0, 0.0, 900.0], [1.0, 0.0, 0.0], 0));
    }
}
