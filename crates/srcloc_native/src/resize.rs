//! The query at the model's working size (`srcloc.localize.to_working_size`): OpenCV's
//! `INTER_AREA` when shrinking, `INTER_LINEAR` when enlarging, K scaled with the image.

use nalgebra::Matrix3;

/// `(H, W, 3)` RGB `src` resized to `dst_hw`, and `k` scaled with it: pixel centres scale
/// about the image corner, `x' + 0.5 = s (x + 0.5)`.
///
/// Shrinking averages each destination pixel's footprint (OpenCV's `INTER_AREA`: whole-ratio
/// sizes as its fast path rounds, fractional ones weighted by overlap); enlarging is
/// bilinear on pixel centres with OpenCV's 11-bit fixed-point weights (`INTER_LINEAR`).
/// Either equals `cv2.resize` to within one intensity level. A size that shrinks the width
/// but enlarges the height is resized bilinearly, where Python's `INTER_AREA` differs more.
pub fn to_working_size(
    src: &[u8],
    src_hw: [usize; 2],
    k: &Matrix3<f64>,
    dst_hw: [usize; 2],
) -> (Vec<u8>, Matrix3<f64>) {
    let [h, w] = src_hw;
    let [dh, dw] = dst_hw;
    let (sx, sy) = (dw as f64 / w as f64, dh as f64 / h as f64);
    let scale = Matrix3::new(
        sx,
        0.0,
        0.5 * sx - 0.5,
        0.0,
        sy,
        0.5 * sy - 0.5,
        0.0,
        0.0,
        1.0,
    );
    let out = if sx < 1.0 && sy <= 1.0 {
        area(src, src_hw, dst_hw)
    } else {
        bilinear(src, src_hw, dst_hw)
    };
    (out, scale * k)
}

/// Per destination index, the source indices and weights (summing to 1) of its footprint.
fn footprints(src: usize, dst: usize) -> Vec<Vec<(usize, f64)>> {
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|d| {
            let (lo, hi) = (d as f64 * scale, (d as f64 + 1.0) * scale);
            let mut taps = Vec::new();
            let mut s = lo.floor() as usize;
            while (s as f64) < hi && s < src {
                let overlap = (hi.min(s as f64 + 1.0) - lo.max(s as f64)).max(0.0);
                if overlap > 1e-9 {
                    taps.push((s, overlap / scale));
                }
                s += 1;
            }
            taps
        })
        .collect()
}

fn area(src: &[u8], [h, w]: [usize; 2], [dh, dw]: [usize; 2]) -> Vec<u8> {
    let mut out = vec![0u8; dh * dw * 3];
    if h % dh == 0 && w % dw == 0 {
        // OpenCV's fast path: the integer mean, rounded half up.
        let (fy, fx) = (h / dh, w / dw);
        let n = (fy * fx) as u32;
        for y in 0..dh {
            for x in 0..dw {
                for ch in 0..3 {
                    let mut sum = 0u32;
                    for yy in y * fy..(y + 1) * fy {
                        for xx in x * fx..(x + 1) * fx {
                            sum += u32::from(src[(yy * w + xx) * 3 + ch]);
                        }
                    }
                    out[(y * dw + x) * 3 + ch] = ((sum + n / 2) / n) as u8;
                }
            }
        }
        return out;
    }
    let (ty, tx) = (footprints(h, dh), footprints(w, dw));
    for (y, rows) in ty.iter().enumerate() {
        for (x, cols) in tx.iter().enumerate() {
            for ch in 0..3 {
                let mut acc = 0f64;
                for &(sy, wy) in rows {
                    for &(sx, wx) in cols {
                        acc += wy * wx * f64::from(src[(sy * w + sx) * 3 + ch]);
                    }
                }
                out[(y * dw + x) * 3 + ch] = acc.round_ties_even().clamp(0.0, 255.0) as u8;
            }
        }
    }
    out
}

/// OpenCV's bilinear taps of one axis: the first source index and its 11-bit weight.
fn linear_taps(src: usize, dst: usize) -> Vec<(usize, i64)> {
    const ONE: i64 = 1 << 11;
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|d| {
            let f = (d as f64 + 0.5) * scale - 0.5;
            let mut s = f.floor();
            let mut frac = f - s;
            if s < 0.0 {
                s = 0.0;
                frac = 0.0;
            }
            if s as usize >= src - 1 {
                s = (src - 1) as f64;
                frac = 0.0;
            }
            (s as usize, ((1.0 - frac) * ONE as f64).round() as i64)
        })
        .collect()
}

fn bilinear(src: &[u8], [h, w]: [usize; 2], [dh, dw]: [usize; 2]) -> Vec<u8> {
    const ONE: i64 = 1 << 11;
    let (ty, tx) = (linear_taps(h, dh), linear_taps(w, dw));
    let mut out = vec![0u8; dh * dw * 3];
    for (y, &(sy, wy)) in ty.iter().enumerate() {
        let sy1 = (sy + 1).min(h - 1);
        for (x, &(sx, wx)) in tx.iter().enumerate() {
            let sx1 = (sx + 1).min(w - 1);
            for ch in 0..3 {
                let px = |yy: usize, xx: usize| i64::from(src[(yy * w + xx) * 3 + ch]);
                let row = |yy: usize| px(yy, sx) * wx + px(yy, sx1) * (ONE - wx);
                let v = (row(sy) * wy + row(sy1) * (ONE - wy) + (1 << 21)) >> 22;
                out[(y * dw + x) * 3 + ch] = v.clamp(0, 255) as u8;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn halving_averages_blocks_and_scales_k_about_the_corner() {
        let src: Vec<u8> = (0..4 * 4 * 3).map(|i| (i * 5) as u8).collect();
        let k = Matrix3::new(100.0, 0.0, 1.5, 0.0, 100.0, 1.5, 0.0, 0.0, 1.0);
        let (out, k2) = to_working_size(&src, [4, 4], &k, [2, 2]);
        let mean = |y: usize, x: usize| {
            let v: u32 = [(0, 0), (0, 1), (1, 0), (1, 1)]
                .iter()
                .map(|(a, b)| u32::from(src[((2 * y + a) * 4 + 2 * x + b) * 3]))
                .sum();
            ((v + 2) / 4) as u8
        };
        assert_eq!(out[0], mean(0, 0));
        assert_eq!(out[(2 + 1) * 3], mean(1, 1));
        // The centre of the 4-pixel image (x = 1.5) is the centre of the 2-pixel one (0.5).
        assert_eq!((k2[(0, 0)], k2[(0, 2)]), (50.0, 0.5));
    }

    #[test]
    fn the_same_size_is_kept_and_fractional_area_weights_sum_to_one() {
        let src = vec![200u8; 5 * 7 * 3];
        let k = Matrix3::identity();
        assert_eq!(to_working_size(&src, [5, 7], &k, [5, 7]).0, src);
        assert!(
            to_working_size(&src, [5, 7], &k, [3, 4])
                .0
                .iter()
                .all(|&v| v == 200)
        );
        assert!(
            to_working_size(&src, [5, 7], &k, [9, 11])
                .0
                .iter()
                .all(|&v| v == 200)
        );
    }
}
