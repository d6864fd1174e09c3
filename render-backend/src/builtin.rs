//! Analytic test volumes, all cubes with unit spacing over [−1, 1]³, stored as u8.
//!
//! `builtin:NAME[:SIZE]` picks one; SIZE is the edge length in voxels.

use crate::bricks::Region;
use crate::volume::{Volume, VolumeError, VoxelData};

/// Radius (in [−1, 1] units) of `builtin:sphere`, whose 0.5 level set is this sphere.
pub const SPHERE_RADIUS: f64 = 0.75;
/// Shell radii of `builtin:nested-spheres`, inner to outer, and their densities.
pub const NESTED_SHELLS: [(f64, f64); 3] = [(0.3, 1.0), (0.55, 0.7), (0.8, 0.45)];
/// Half thickness of each nested shell.
pub const SHELL_HALF_WIDTH: f64 = 0.06;

pub const NAMES: [&str; 6] = ["marschner-lobb", "nested-spheres", "gradient", "sphere", "occluder", "ct"];

pub fn from_spec(spec: &str) -> Result<Volume, VolumeError> {
    from_spec_region(spec, None)
}

/// A builtin's name and edge length, from `NAME[:SIZE]`.
pub fn parse_spec(spec: &str) -> Result<(&str, usize), VolumeError> {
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
    let default = match name {
        "marschner-lobb" | "occluder" | "sphere" => 64,
        "nested-spheres" => 96,
        "gradient" => 32,
        "ct" => 128,
        _ => return Err(VolumeError::UnknownBuiltin(spec.to_string())),
    };
    Ok((name, size.unwrap_or(default)))
}

/// Only `region` of a builtin (the whole when `None`), generated without the rest: a rank's
/// brick of a volume larger than one rank should hold. The voxels equal the whole one's,
/// cropped.
pub fn from_spec_region(spec: &str, region: Option<&Region>) -> Result<Volume, VolumeError> {
    let (name, n) = parse_spec(spec)?;
    match name {
        "ct" => ct_region(n, n, region),
        _ => generate(name, n, region),
    }
}

/// A CT-like u16 volume, `n`² × `slices`: air around a cylinder of soft tissue with a bone
/// ring and noise, in HU + 1024 (what a scanner stores with Rescale Intercept −1024), at
/// 0.7 × 0.7 × 1 mm. The 16-bit case of the benchmarks: noisy air, as a scan has.
pub fn ct_like(n: usize, slices: usize) -> Volume {
    ct_region(n, slices, None).expect("the whole volume")
}

/// `region` of [`ct_like`] (the whole when `None`).
fn ct_region(n: usize, slices: usize, region: Option<&Region>) -> Result<Volume, VolumeError> {
    let c = n as f64 / 2.0;
    let (r, data) = fill("ct", [n, n, slices], region, |xi, y, z| {
        let i = xi + n * (y + n * z);
        let (x, y) = (xi as f64 - c, y as f64 - c);
        let rr = (x * x + y * y).sqrt() / c;
        let hu = if rr > 0.9 {
            -1000.0
        } else if rr > 0.8 {
            700.0 + 300.0 * ((z as f64) * 0.05).sin()
        } else {
            40.0 + 20.0 * ((x * 0.3).sin() * (y * 0.2).cos())
        };
        let noise = ((i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 58) as f64;
        (hu + 1024.0 + noise).clamp(0.0, 4095.0) as u16
    })?;
    Volume::new("builtin:ct", label("ct", region, &r), dims_of(&r), [0.7, 0.7, 1.0], VoxelData::U16(data))
}

/// The voxels of `region` (the whole when `None`) of a volume of `dims`, from their indices,
/// slices in parallel; with the region.
fn fill<T: Send + Copy + Default>(
    name: &str,
    dims: [usize; 3],
    region: Option<&Region>,
    voxel: impl Fn(usize, usize, usize) -> T + Sync,
) -> Result<(Region, Vec<T>), VolumeError> {
    use rayon::prelude::*;
    let r = region.cloned().unwrap_or([0..dims[0], 0..dims[1], 0..dims[2]]);
    if r.iter().zip(dims).any(|(a, d)| a.start >= a.end || a.end > d) {
        return Err(VolumeError::Region { volume: format!("builtin:{name}:{}", dims[0]), region: r, dims });
    }
    // Filled in place, a slice per task: collecting an iterator of slices would hold the
    // volume twice for a moment, and a rank's memory bound counts that peak.
    let [xs, ys, zs] = r.clone();
    let mut data = vec![T::default(); dims_of(&r).iter().product()];
    data.par_chunks_mut(xs.len() * ys.len()).zip(zs).for_each(|(slice, z)| {
        let voxels = ys.clone().flat_map(|y| xs.clone().map(move |x| (x, y)));
        for (v, (x, y)) in slice.iter_mut().zip(voxels) {
            *v = voxel(x, y, z);
        }
    });
    Ok((r, data))
}

fn dims_of(r: &Region) -> [usize; 3] {
    std::array::from_fn(|a| r[a].len())
}

/// A builtin's name, with the region where it is a part.
fn label(name: &str, region: Option<&Region>, r: &Region) -> String {
    match region {
        Some(_) => format!("{name} {r:?}"),
        None => name.to_string(),
    }
}

/// Density of the occluder's block, and of the wall behind it.
pub const OCCLUDER_DENSITY: f64 = 1.0;
pub const WALL_DENSITY: f64 = 0.6;

/// A scene made for hole filling: an opaque block (|x|, |y| < 0.25, 0.2 < z < 0.6, in
/// [−1, 1]³) in front of a wall (z < −0.5) seen from +z. Any sideways step uncovers wall
/// that the block hid, and the two densities map to two colors under `iso:0.5`.
pub fn occluder(n: usize) -> Volume {
    generated("occluder", n)
}

/// Fills `region` (the whole when `None`) of the n³ u8 volume `name` from its [`field`] at the
/// voxel centres.
fn generate(name: &str, n: usize, region: Option<&Region>) -> Result<Volume, VolumeError> {
    let f = field(name, n).ok_or_else(|| VolumeError::UnknownBuiltin(name.to_string()))?;
    let c = |i: usize| (i as f64 + 0.5) / n as f64 * 2.0 - 1.0;
    let (r, data) = fill(name, [n; 3], region, |x, y, z| (f(c(x), c(y), c(z)).clamp(0.0, 1.0) * 255.0).round() as u8)?;
    Volume::new(format!("builtin:{name}"), label(name, region, &r), dims_of(&r), [1.0; 3], VoxelData::U8(data))
}

/// The density of the generated builtins, at a voxel centre in [−1, 1]³, in [0, 1].
fn field(name: &str, n: usize) -> Option<Box<dyn Fn(f64, f64, f64) -> f64 + Send + Sync>> {
    use std::f64::consts::PI;
    Some(match name {
        // Marschner & Lobb 1994: f_M = 6, α = 0.25.
        "marschner-lobb" => Box::new(|x, y, z| {
            let (fm, a) = (6.0, 0.25);
            let r = (x * x + y * y).sqrt();
            let rho_r = (2.0 * PI * fm * (PI * r / 2.0).cos()).cos();
            (1.0 - (PI * z / 2.0).sin() + a * (1.0 + rho_r)) / (2.0 * (1.0 + a))
        }),
        "nested-spheres" => Box::new(|x, y, z| {
            let r = (x * x + y * y + z * z).sqrt();
            NESTED_SHELLS
                .iter()
                .map(|&(radius, density)| density * (1.0 - (r - radius).abs() / SHELL_HALF_WIDTH).max(0.0))
                .fold(0.0, f64::max)
        }),
        "gradient" => Box::new(|x, _, _| (x + 1.0) * 0.5),
        "sphere" => {
            let h = 2.0 / n as f64;
            Box::new(move |x, y, z| 0.5 - ((x * x + y * y + z * z).sqrt() - SPHERE_RADIUS) / (2.0 * h))
        }
        "occluder" => Box::new(|x, y, z| {
            if x.abs() < 0.25 && y.abs() < 0.25 && (0.2..0.6).contains(&z) {
                OCCLUDER_DENSITY
            } else if z < -0.5 {
                WALL_DENSITY
            } else {
                0.0
            }
        }),
        _ => return None,
    })
}

fn generated(name: &str, n: usize) -> Volume {
    generate(name, n, None).expect("a generated builtin of n³ voxels")
}

/// Marschner & Lobb 1994: f_M = 6, α = 0.25.
pub fn marschner_lobb(n: usize) -> Volume {
    generated("marschner-lobb", n)
}

/// Three nested translucent shells (thesis Fig. 6.3): each a tent profile in radius.
pub fn nested_spheres(n: usize) -> Volume {
    generated("nested-spheres", n)
}

/// Density ramps linearly along x, from 0 to 1.
pub fn gradient(n: usize) -> Volume {
    generated("gradient", n)
}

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

/// A solid ball of radius [`SPHERE_RADIUS`]: the value falls linearly with distance across two
/// voxels around the surface, so its 0.5 level set is the sphere, to within u8 rounding.
pub fn sphere(n: usize) -> Volume {
    generated("sphere", n)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A brick generated alone is the whole volume's brick, voxel for voxel, for every builtin
    /// (an odd size, and a box touching one face only).
    #[test]
    fn a_region_is_the_whole_volume_cropped() {
        let r: Region = [3..11, 0..17, 9..16];
        for name in NAMES {
            let spec = format!("{name}:17");
            let part = from_spec_region(&spec, Some(&r)).unwrap();
            assert_eq!(part.dims, [8, 17, 7], "{name}");
            assert!(from_spec(&spec).unwrap().crop(&r).unwrap().data == part.data, "{name}");
        }
        for bad in [[0..18, 0..1, 0..1], [5..5, 0..1, 0..1]] {
            let e = from_spec_region("sphere:17", Some(&bad)).unwrap_err().to_string();
            assert!(e.contains("not inside"), "{e}");
        }
    }
}
