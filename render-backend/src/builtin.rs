//! Analytic test volumes, all cubes with unit spacing over [−1, 1]³, stored as u8.
//!
//! `builtin:NAME[:SIZE]` picks one; SIZE is the edge length in voxels.

use crate::volume::{Volume, VolumeError, VoxelData};

/// Radius (in [−1, 1] units) of `builtin:sphere`, whose 0.5 level set is this sphere.
pub const SPHERE_RADIUS: f64 = 0.75;
/// Shell radii of `builtin:nested-spheres`, inner to outer, and their densities.
pub const NESTED_SHELLS: [(f64, f64); 3] = [(0.3, 1.0), (0.55, 0.7), (0.8, 0.45)];
/// Half thickness of each nested shell.
pub const SHELL_HALF_WIDTH: f64 = 0.06;

pub const NAMES: [&str; 6] = ["marschner-lobb", "nested-spheres", "gradient", "sphere", "occluder", "ct"];

pub fn from_spec(spec: &str) -> Result<Volume, VolumeError> {
    let (name, size) = match spec.split_once(':') {
        Some((n, s)) => {
            let size = s
                .parse::<usize>()
                .ok()
                .filter(|s| (2..=1024).contains(s))
                .ok_or_else(|| VolumeError::UnknownBuiltin(format!("{spec} (SIZE must be 2..=1024)")))?;
            (n, Some(size))
        }
        None => (spec, None),
    };
    match name {
        "marschner-lobb" => Ok(marschner_lobb(size.unwrap_or(64))),
        "nested-spheres" => Ok(nested_spheres(size.unwrap_or(96))),
        "gradient" => Ok(gradient(size.unwrap_or(32))),
        "sphere" => Ok(sphere(size.unwrap_or(64))),
        "occluder" => Ok(occluder(size.unwrap_or(64))),
        "ct" => {
            let n = size.unwrap_or(128);
            Ok(ct_like(n, n))
        }
        _ => Err(VolumeError::UnknownBuiltin(spec.to_string())),
    }
}

/// A CT-like u16 volume, `n`² × `slices`: air around a cylinder of soft tissue with a bone
/// ring and noise, in HU + 1024 (what a scanner stores with Rescale Intercept −1024), at
/// 0.7 × 0.7 × 1 mm. The 16-bit case of the benchmarks: noisy air, as a scan has.
pub fn ct_like(n: usize, slices: usize) -> Volume {
    let mut data = vec![0u16; n * n * slices];
    let c = n as f64 / 2.0;
    for (i, v) in data.iter_mut().enumerate() {
        let (x, y, z) = ((i % n) as f64 - c, ((i / n) % n) as f64 - c, i / (n * n));
        let r = (x * x + y * y).sqrt() / c;
        let hu = if r > 0.9 {
            -1000.0
        } else if r > 0.8 {
            700.0 + 300.0 * ((z as f64) * 0.05).sin()
        } else {
            40.0 + 20.0 * ((x * 0.3).sin() * (y * 0.2).cos())
        };
        let noise = ((i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 58) as f64;
        *v = (hu + 1024.0 + noise).clamp(0.0, 4095.0) as u16;
    }
    Volume::new("builtin:ct", "ct", [n, n, slices], [0.7, 0.7, 1.0], VoxelData::U16(data)).expect("dims match the data")
}

/// Density of the occluder's block, and of the wall behind it.
pub const OCCLUDER_DENSITY: f64 = 1.0;
pub const WALL_DENSITY: f64 = 0.6;

/// A scene made for hole filling: an opaque block (|x|, |y| < 0.25, 0.2 < z < 0.6, in
/// [−1, 1]³) in front of a wall (z < −0.5) seen from +z. Any sideways step uncovers wall
/// that the block hid, and the two densities map to two colors under `iso:0.5`.
pub fn occluder(n: usize) -> Volume {
    generate("occluder", n, |x, y, z| {
        if x.abs() < 0.25 && y.abs() < 0.25 && (0.2..0.6).contains(&z) {
            OCCLUDER_DENSITY
        } else if z < -0.5 {
            WALL_DENSITY
        } else {
            0.0
        }
    })
}

/// Fills an n³ u8 volume from a function of the voxel centre in [−1, 1]³ returning [0, 1].
fn generate(name: &str, n: usize, f: impl Fn(f64, f64, f64) -> f64) -> Volume {
    let c = |i: usize| (i as f64 + 0.5) / n as f64 * 2.0 - 1.0;
    let mut data = Vec::with_capacity(n * n * n);
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                data.push((f(c(x), c(y), c(z)).clamp(0.0, 1.0) * 255.0).round() as u8);
            }
        }
    }
    Volume::new(format!("builtin:{name}"), name, [n, n, n], [1.0; 3], VoxelData::U8(data))
        .expect("builtin dims match their data")
}

/// Marschner & Lobb 1994: f_M = 6, α = 0.25.
pub fn marschner_lobb(n: usize) -> Volume {
    use std::f64::consts::PI;
    let (fm, a) = (6.0, 0.25);
    generate("marschner-lobb", n, |x, y, z| {
        let r = (x * x + y * y).sqrt();
        let rho_r = (2.0 * PI * fm * (PI * r / 2.0).cos()).cos();
        (1.0 - (PI * z / 2.0).sin() + a * (1.0 + rho_r)) / (2.0 * (1.0 + a))
    })
}

/// Three nested translucent shells (thesis Fig. 6.3): each a tent profile in radius.
pub fn nested_spheres(n: usize) -> Volume {
    generate("nested-spheres", n, |x, y, z| {
        let r = (x * x + y * y + z * z).sqrt();
        NESTED_SHELLS
            .iter()
            .map(|&(radius, density)| density * (1.0 - (r - radius).abs() / SHELL_HALF_WIDTH).max(0.0))
            .fold(0.0, f64::max)
    })
}

/// Density ramps linearly along x, from 0 to 1.
pub fn gradient(n: usize) -> Volume {
    generate("gradient", n, |x, _, _| (x + 1.0) * 0.5)
}

/// A solid ball of radius [`SPHERE_RADIUS`]: the value falls linearly with distance across two
/// voxels around the surface, so its 0.5 level set is the sphere, to within u8 rounding.
/// A time series of `n`³ u8 balls, 200 inside, one step per radius (voxels), about the grid's
/// centre: the steps differ in a known way.
pub fn growing_ball(n: usize, radii: impl IntoIterator<Item = f64>) -> Vec<Volume> {
    let c = (n as f64 - 1.0) / 2.0;
    radii
        .into_iter()
        .map(|r| {
            let data = (0..n * n * n)
                .map(|i| {
                    let (x, y, z) = ((i % n) as f64 - c, ((i / n) % n) as f64 - c, (i / (n * n)) as f64 - c);
                    if (x * x + y * y + z * z).sqrt() < r {
                        200
                    } else {
                        0
                    }
                })
                .collect();
            Volume::new("builtin", "ball", [n; 3], [1.0; 3], VoxelData::U8(data)).expect("n³ voxels")
        })
        .collect()
}

pub fn sphere(n: usize) -> Volume {
    let h = 2.0 / n as f64;
    generate("sphere", n, |x, y, z| 0.5 - ((x * x + y * y + z * z).sqrt() - SPHERE_RADIUS) / (2.0 * h))
}
