//! u8 voxels with their trilinear neighbourhoods: word `i` holds the 2×2×2 voxels from voxel
//! `i` up, byte `dx + 2·dy + 4·dz`, neighbours past the last voxel of an axis clamped to it. A
//! trilinear sample then reads one 8-byte word a lane instead of four 4-byte words (one per row
//! of two): the voxel gathers were 27 % of the AVX-512 kernel's time on brainsmall. It costs 8
//! bytes a voxel, and the reads wait on where the words are: while the cubes stay in the
//! last-level cache they are faster (brainsmall, 11 MB of cubes: 8–16 %), at 16 MB even, and
//! from DRAM slower (256³, 134 MB: 7–35 %). So only volumes of up to [`MAX_BYTES`] of cubes get
//! them.
//!
//! The sampled values are the same voxels, blended in the same order, so frames are bit for bit
//! the plain layout's. At a clamped neighbour the plain layout reads the next row's voxel
//! instead, always weighted by exactly 0 there.

use crate::volume::{Volume, VoxelData};
use rayon::prelude::*;

/// The most memory the cubes may take: 2 Mi voxels (128³), whose cubes still sit in a server
/// CPU's last-level cache beside the rest of the frame's data.
pub const MAX_BYTES: usize = 16 << 20;

/// The cubes of a u8 volume within [`MAX_BYTES`]; `None` for other volumes.
pub(crate) fn build(vol: &Volume) -> Option<Vec<u64>> {
    let VoxelData::U8(v) = &vol.data else { return None };
    if v.is_empty() || v.len().checked_mul(8)? > MAX_BYTES {
        return None;
    }
    let [nx, ny, _] = vol.dims;
    let nz = v.len() / (nx * ny);
    let mut out = vec![0u64; v.len()];
    out.par_chunks_mut(nx * ny).enumerate().for_each(|(z, slab)| {
        let z1 = (z + 1).min(nz - 1);
        for y in 0..ny {
            let y1 = (y + 1).min(ny - 1);
            let rows = [(y, z), (y1, z), (y, z1), (y1, z1)].map(|(y, z)| &v[(z * ny + y) * nx..][..nx]);
            for (x, word) in slab[y * nx..][..nx].iter_mut().enumerate() {
                let x1 = (x + 1).min(nx - 1);
                let mut bytes = [0u8; 8];
                for (k, row) in rows.iter().enumerate() {
                    bytes[2 * k] = row[x];
                    bytes[2 * k + 1] = row[x1];
                }
                *word = u64::from_le_bytes(bytes);
            }
        }
    });
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_word_holds_its_clamped_neighbourhood() {
        let dims = [5, 3, 2];
        let data: Vec<u8> = (0..30).map(|i| (i * 7 + 3) as u8).collect();
        let vol = Volume::new("t", "t", dims, [1.0; 3], VoxelData::U8(data.clone())).unwrap();
        let cubes = build(&vol).unwrap();
        let at = |x: usize, y: usize, z: usize| data[(z.min(1) * 3 + y.min(2)) * 5 + x.min(4)];
        for z in 0..2 {
            for y in 0..3 {
                for x in 0..5 {
                    let b = cubes[(z * 3 + y) * 5 + x].to_le_bytes();
                    for k in 0..8 {
                        assert_eq!(b[k], at(x + (k & 1), y + (k >> 1 & 1), z + (k >> 2)), "({x}, {y}, {z}) byte {k}");
                    }
                }
            }
        }
        let u16 = Volume::new("t", "t", dims, [1.0; 3], VoxelData::U16(vec![0; 30])).unwrap();
        assert!(build(&u16).is_none(), "only u8 volumes have cubes");
    }
}
