//! The reference loader's resize: keep the aspect ratio, OpenCV `INTER_NEAREST_EXACT`, centred
//! zero padding. Used to render the loader's input size directly (only the pixels it would keep)
//! and, in tests, to check that against resizing a full render.

/// The size the loader resizes a `src_w` x `src_h` image to before padding it to
/// `dst_w` x `dst_h` (aspect ratio kept; the larger side decides, as in the reference).
pub fn kept_aspect_size(src_w: u32, src_h: u32, dst_w: u32, dst_h: u32) -> (u32, u32) {
    if src_w > src_h {
        (dst_w, (src_h as f64 * (dst_w as f64 / src_w as f64)) as u32)
    } else {
        ((src_w as f64 * (dst_h as f64 / src_h as f64)) as u32, dst_h)
    }
}

/// Source index of every destination index of an OpenCV `INTER_NEAREST_EXACT` resize from
/// `src` to `dst` samples (16-bit fixed point, pixel-centre aligned), `[dst]`.
pub fn nearest_exact_indices(src: u32, dst: u32) -> Vec<u32> {
    if dst == 0 || src == 0 {
        return Vec::new();
    }
    let s = src as i64;
    let d = dst as i64;
    let step = ((s << 16) + d / 2) / d;
    let start = step / 2 - s % 2;
    (0..d)
        .map(|x| (((step * x + start) >> 16).clamp(0, s - 1)) as u32)
        .collect()
}

/// Resizes a row-major `[src_h * src_w]` image of points as the loader does to
/// `dst_w` x `dst_h`, `[dst_h * dst_w]`; `None` if `points.len() != src_w * src_h`.
pub fn loader_resize_points(
    points: &[[f32; 3]],
    src_w: u32,
    src_h: u32,
    dst_w: u32,
    dst_h: u32,
) -> Option<Vec<[f32; 3]>> {
    if points.len() != src_w as usize * src_h as usize {
        return None;
    }
    let (rw, rh) = kept_aspect_size(src_w, src_h, dst_w, dst_h);
    let (rw, rh) = if (rw, rh) == (src_w, src_h) {
        (src_w, src_h)
    } else {
        (rw, rh)
    };
    let cols = nearest_exact_indices(src_w, rw);
    let rows = nearest_exact_indices(src_h, rh);
    let left = (dst_w.saturating_sub(rw) / 2) as usize;
    let top = (dst_h.saturating_sub(rh) / 2) as usize;
    let mut out = vec![[0.0f32; 3]; dst_w as usize * dst_h as usize];
    for (r, &sr) in rows.iter().enumerate() {
        for (c, &sc) in cols.iter().enumerate() {
            let src = points.get(sr as usize * src_w as usize + sc as usize)?;
            if let Some(o) = out.get_mut((top + r) * dst_w as usize + left + c) {
                *o = *src;
            }
        }
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn working_to_network_size() {
        assert_eq!(kept_aspect_size(516, 386, 128, 96), (128, 95));
        assert_eq!(kept_aspect_size(2064, 1544, 516, 386), (516, 386));
    }

    #[test]
    fn identity_and_downscale_indices() {
        assert_eq!(nearest_exact_indices(5, 5), vec![0, 1, 2, 3, 4]);
        // The centre of destination pixel x maps to source coordinate 2x + 1: the right one
        // of each pair.
        assert_eq!(nearest_exact_indices(8, 4), vec![1, 3, 5, 7]);
        let idx = nearest_exact_indices(516, 128);
        assert_eq!(idx.len(), 128);
        assert!(idx.windows(2).all(|w| w[1] > w[0]) && *idx.last().unwrap() < 516);
        assert_eq!(idx[0], 2);
    }
}
