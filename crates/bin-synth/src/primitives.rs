//! Analytic ray intersections with the scene's primitives, in the camera frame (f32, mm).
//!
//! A ray is `o + t d` with `d` not necessarily unit length; intersections report `t` in units of
//! `d` (for camera rays `d = ((u - cx)/fx, (v - cy)/fy, 1)`, so `t` is the depth z in mm).

/// A 3-vector of f32.
pub type V3 = [f32; 3];

#[inline]
pub(crate) fn dot(a: V3, b: V3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
pub(crate) fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// An oriented frame: `axes[i]` is local axis i expressed in the camera frame (unit vectors).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frame {
    /// Origin of the local frame in the camera frame, mm.
    pub origin: V3,
    /// Local x, y, z axes in the camera frame (orthonormal, right-handed).
    pub axes: [V3; 3],
}

impl Frame {
    #[inline]
    fn local_point(&self, p: V3) -> V3 {
        let q = sub(p, self.origin);
        [
            dot(q, self.axes[0]),
            dot(q, self.axes[1]),
            dot(q, self.axes[2]),
        ]
    }

    #[inline]
    fn local_dir(&self, d: V3) -> V3 {
        [
            dot(d, self.axes[0]),
            dot(d, self.axes[1]),
            dot(d, self.axes[2]),
        ]
    }

    #[inline]
    fn camera_dir(&self, d: V3) -> V3 {
        let a = self.axes;
        [
            a[0][0] * d[0] + a[1][0] * d[1] + a[2][0] * d[2],
            a[0][1] * d[0] + a[1][1] * d[1] + a[2][1] * d[2],
            a[0][2] * d[0] + a[1][2] * d[1] + a[2][2] * d[2],
        ]
    }

    /// Maps a local point to the camera frame.
    pub fn camera_point(&self, p: V3) -> V3 {
        let d = self.camera_dir(p);
        [
            d[0] + self.origin[0],
            d[1] + self.origin[1],
            d[2] + self.origin[2],
        ]
    }
}

/// The shape of a primitive.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Shape {
    /// An oriented box with half extents along the frame's axes, mm.
    Cuboid {
        /// Half extents along local x, y, z, mm.
        half_mm: V3,
    },
    /// A solid cylinder along the frame's z axis, centred on the origin.
    Cylinder {
        /// Radius, mm.
        radius_mm: f32,
        /// Half of the length along local z, mm.
        half_length_mm: f32,
    },
    /// The plane z = 0 of the frame (normal = local +z), infinite.
    Plane,
}

/// One scene primitive in the camera frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Primitive {
    /// Pose of the primitive's local frame.
    pub frame: Frame,
    /// Its shape.
    pub shape: Shape,
}

/// A ray hit: parameter `t` and the outward unit normal in the camera frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Ray parameter of the hit.
    pub t: f32,
    /// Unit surface normal at the hit (camera frame).
    pub normal: V3,
}

impl Primitive {
    /// The nearest hit with `t_min < t < t_max`, if any.
    #[inline]
    pub fn intersect(&self, o: V3, d: V3, t_min: f32, t_max: f32) -> Option<Hit> {
        let lo = self.frame.local_point(o);
        let ld = self.frame.local_dir(d);
        let (t, n_local) = match self.shape {
            Shape::Cuboid { half_mm } => intersect_cuboid(lo, ld, half_mm, t_min, t_max)?,
            Shape::Cylinder {
                radius_mm,
                half_length_mm,
            } => intersect_cylinder(lo, ld, radius_mm, half_length_mm, t_min, t_max)?,
            Shape::Plane => {
                if ld[2].abs() < 1e-9 {
                    return None;
                }
                let t = -lo[2] / ld[2];
                if t <= t_min || t >= t_max {
                    return None;
                }
                (t, [0.0, 0.0, 1.0])
            }
        };
        Some(Hit {
            t,
            normal: self.frame.camera_dir(n_local),
        })
    }

    /// The eight corners of the primitive's bounding box in the camera frame (`None` for planes).
    pub fn bounding_corners(&self) -> Option<[V3; 8]> {
        let h = match self.shape {
            Shape::Cuboid { half_mm } => half_mm,
            Shape::Cylinder {
                radius_mm,
                half_length_mm,
            } => [radius_mm, radius_mm, half_length_mm],
            Shape::Plane => return None,
        };
        let mut out = [[0.0; 3]; 8];
        for (i, c) in out.iter_mut().enumerate() {
            let s = |bit: usize| if i & bit != 0 { 1.0 } else { -1.0 };
            *c = self
                .frame
                .camera_point([s(1) * h[0], s(2) * h[1], s(4) * h[2]]);
        }
        Some(out)
    }
}

#[inline]
fn intersect_cuboid(o: V3, d: V3, h: V3, t_min: f32, t_max: f32) -> Option<(f32, V3)> {
    let mut t0 = f32::NEG_INFINITY;
    let mut t1 = f32::INFINITY;
    let mut axis = 0usize;
    let mut sign = 1.0f32;
    for i in 0..3 {
        if d[i].abs() < 1e-12 {
            if o[i].abs() > h[i] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / d[i];
        let mut a = (-h[i] - o[i]) * inv;
        let mut b = (h[i] - o[i]) * inv;
        // Entering through the -h face when d > 0 (normal -axis), through +h when d < 0.
        let mut s = -1.0;
        if a > b {
            std::mem::swap(&mut a, &mut b);
            s = 1.0;
        }
        if a > t0 {
            t0 = a;
            axis = i;
            sign = s;
        }
        t1 = t1.min(b);
        if t0 > t1 {
            return None;
        }
    }
    if t0 > t_min && t0 < t_max {
        let mut n = [0.0; 3];
        n[axis] = sign;
        Some((t0, n))
    } else {
        None
    }
}

#[inline]
fn intersect_cylinder(o: V3, d: V3, r: f32, hl: f32, t_min: f32, t_max: f32) -> Option<(f32, V3)> {
    let mut best: Option<(f32, V3)> = None;
    let a = d[0] * d[0] + d[1] * d[1];
    if a > 1e-12 {
        let b = o[0] * d[0] + o[1] * d[1];
        let c = o[0] * o[0] + o[1] * o[1] - r * r;
        let disc = b * b - a * c;
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / a;
            if t > t_min && t < t_max {
                let z = o[2] + t * d[2];
                if z.abs() <= hl {
                    let x = o[0] + t * d[0];
                    let y = o[1] + t * d[1];
                    best = Some((t, [x / r, y / r, 0.0]));
                }
            }
        }
    }
    if d[2].abs() > 1e-12 {
        for (zc, nz) in [(hl, 1.0f32), (-hl, -1.0f32)] {
            // Only the cap facing the ray can be its first hit.
            if d[2] * nz >= 0.0 {
                continue;
            }
            let t = (zc - o[2]) / d[2];
            if t > t_min && t < t_max && best.is_none_or(|(bt, _)| t < bt) {
                let x = o[0] + t * d[0];
                let y = o[1] + t * d[1];
                if x * x + y * y <= r * r {
                    best = Some((t, [0.0, 0.0, nz]));
                }
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    fn identity_at(origin: V3) -> Frame {
        Frame {
            origin,
            axes: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        }
    }

    #[test]
    fn cuboid_front_face_hit() {
        let p = Primitive {
            frame: identity_at([0.0, 0.0, 1000.0]),
            shape: Shape::Cuboid {
                half_mm: [100.0, 100.0, 50.0],
            },
        };
        let h = p
            .intersect([0.0; 3], [0.05, 0.0, 1.0], 0.0, f32::INFINITY)
            .unwrap();
        assert!((h.t - 950.0).abs() < 1e-3);
        assert_eq!(h.normal, [0.0, 0.0, -1.0]);
        assert!(p
            .intersect([0.0; 3], [0.2, 0.0, 1.0], 0.0, f32::INFINITY)
            .is_none());
        assert!(p.intersect([0.0; 3], [0.0, 0.0, 1.0], 0.0, 900.0).is_none());
    }

    #[test]
    fn cylinder_side_and_cap_hits() {
        // Axis along camera x: the side faces the camera.
        let side = Primitive {
            frame: Frame {
                origin: [0.0, 0.0, 500.0],
                axes: [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]],
            },
            shape: Shape::Cylinder {
                radius_mm: 50.0,
                half_length_mm: 100.0,
            },
        };
        let h = side
            .intersect([0.0; 3], [0.0, 0.0, 1.0], 0.0, f32::INFINITY)
            .unwrap();
        assert!((h.t - 450.0).abs() < 1e-3, "{h:?}");
        assert!((h.normal[2] + 1.0).abs() < 1e-5);
        // Axis along the view direction: the near cap.
        let cap = Primitive {
            frame: identity_at([0.0, 0.0, 500.0]),
            shape: Shape::Cylinder {
                radius_mm: 50.0,
                half_length_mm: 100.0,
            },
        };
        let h = cap
            .intersect([0.0; 3], [0.01, 0.0, 1.0], 0.0, f32::INFINITY)
            .unwrap();
        assert!((h.t - 400.0).abs() < 1e-3 && h.normal == [0.0, 0.0, -1.0]);
    }

    #[test]
    fn plane_hit_and_bounds() {
        let p = Primitive {
            frame: Frame {
                origin: [0.0, 0.0, 800.0],
                axes: [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]],
            },
            shape: Shape::Plane,
        };
        let h = p
            .intersect([0.0; 3], [0.3, 0.1, 1.0], 0.0, f32::INFINITY)
            .unwrap();
        assert!((h.t - 800.0).abs() < 1e-3);
        assert!(p.bounding_corners().is_none());
    }
}
