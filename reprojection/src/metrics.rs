//! Image-quality metrics of thesis 6.5.2, against a fresh rendering of the target view.
//!
//! - **Rectified PSNR**: PSNR over RGB of the pixels the reprojection filled (holes are counted
//!   separately, not as errors), so the two numbers together say how good and how complete.
//! - **Hole fraction**: of the pixels where the ground truth has depth, the share the
//!   reprojection left empty.
//! - **SSIM** (Wang et al. 2004) on luma over the whole image, 8×8 windows at a stride of 4,
//!   holes shown in the background color.

/// PSNR in dB of RGB over the pixels where `mask` is `true`; `f64::INFINITY` when identical,
/// NaN when the mask is empty.
pub fn psnr_masked(a: &[u8], b: &[u8], mask: impl Fn(usize) -> bool) -> f64 {
    let (mut se, mut n) = (0.0f64, 0usize);
    for i in 0..a.len() / 4 {
        if !mask(i) {
            continue;
        }
        for k in 0..3 {
            let d = a[i * 4 + k] as f64 - b[i * 4 + k] as f64;
            se += d * d;
        }
        n += 3;
    }
    if n == 0 {
        return f64::NAN;
    }
    let mse = se / n as f64;
    if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (255.0 * 255.0 / mse).log10()
    }
}

/// PSNR over every pixel.
pub fn psnr(a: &[u8], b: &[u8]) -> f64 {
    psnr_masked(a, b, |_| true)
}

/// Rectified PSNR: only pixels the reprojection filled.
pub fn rectified_psnr(reprojected: &[u8], hole: &[bool], truth: &[u8]) -> f64 {
    psnr_masked(reprojected, truth, |i| !hole[i])
}

/// Share of the ground truth's depth pixels that the reprojection left as holes.
pub fn hole_fraction(hole: &[bool], truth_has_depth: impl Fn(usize) -> bool) -> f64 {
    let (mut covered, mut holes) = (0usize, 0usize);
    for (i, &h) in hole.iter().enumerate() {
        if truth_has_depth(i) {
            covered += 1;
            holes += h as usize;
        }
    }
    if covered == 0 {
        0.0
    } else {
        holes as f64 / covered as f64
    }
}

fn luma(rgba: &[u8], width: usize, height: usize) -> Vec<f64> {
    (0..width * height)
        .map(|i| 0.299 * rgba[i * 4] as f64 + 0.587 * rgba[i * 4 + 1] as f64 + 0.114 * rgba[i * 4 + 2] as f64)
        .collect()
}

/// Mean SSIM of two RGBA8 images.
pub fn ssim(a: &[u8], b: &[u8], width: usize, height: usize) -> f64 {
    const WIN: usize = 8;
    const STRIDE: usize = 4;
    let (c1, c2) = ((0.01 * 255.0f64).powi(2), (0.03 * 255.0f64).powi(2));
    let (ya, yb) = (luma(a, width, height), luma(b, width, height));
    let (mut sum, mut count) = (0.0, 0usize);
    let mut y0 = 0;
    while y0 + WIN <= height {
        let mut x0 = 0;
        while x0 + WIN <= width {
            let (mut ma, mut mb, mut vaa, mut vbb, mut vab) = (0.0, 0.0, 0.0, 0.0, 0.0);
            for y in y0..y0 + WIN {
                for x in x0..x0 + WIN {
                    let (p, q) = (ya[y * width + x], yb[y * width + x]);
                    ma += p;
                    mb += q;
                    vaa += p * p;
                    vbb += q * q;
                    vab += p * q;
                }
            }
            let n = (WIN * WIN) as f64;
            ma /= n;
            mb /= n;
            let (sa, sb, sab) = (vaa / n - ma * ma, vbb / n - mb * mb, vab / n - ma * mb);
            sum += ((2.0 * ma * mb + c1) * (2.0 * sab + c2)) / ((ma * ma + mb * mb + c1) * (sa + sb + c2));
            count += 1;
            x0 += STRIDE;
        }
        y0 += STRIDE;
    }
    if count == 0 {
        f64::NAN
    } else {
        sum / count as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identical_images_are_perfect_and_noise_is_not() {
        let (w, h) = (32, 24);
        let a: Vec<u8> = (0..w * h * 4).map(|i| (i * 37 % 251) as u8).collect();
        assert_eq!(psnr(&a, &a), f64::INFINITY);
        assert!((ssim(&a, &a, w, h) - 1.0).abs() < 1e-12);
        let mut b = a.clone();
        b.iter_mut().step_by(3).for_each(|v| *v = v.wrapping_add(40));
        assert!(psnr(&a, &b) < 30.0);
        assert!(ssim(&a, &b, w, h) < 0.99);
    }

    #[test]
    fn psnr_of_a_known_error() {
        // Every RGB channel off by 1: MSE = 1, PSNR = 20·log10(255).
        let a = vec![10u8; 16];
        let b = vec![11u8; 16];
        assert!((psnr(&a, &b) - 20.0 * 255f64.log10()).abs() < 1e-9);
    }

    #[test]
    fn hole_fraction_counts_only_truth_pixels() {
        let hole = [true, true, false, false];
        assert_eq!(hole_fraction(&hole, |i| i >= 1), 1.0 / 3.0);
    }
}
