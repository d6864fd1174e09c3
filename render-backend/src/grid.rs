//! Empty-space skipping (beyond the thesis; its outlook names it): a macro-cell grid of value
//! min/max, and per transfer function a flag per cell that says every value in it is invisible.
//!
//! A cell of edge `CELL` voxels covers the voxels its samples can read: trilinear reads voxel
//! floor(v) + 1, nearest reads round(v), and one more voxel each side absorbs rounding in where a
//! ray leaves the cell. So skipping never drops a sample with opacity: the image is unchanged.

use crate::tf::Lut;
use crate::volume::Volume;
use rayon::prelude::*;

pub const CELL: usize = 8;

pub struct MacroGrid {
    pub cell: usize,
    pub cells: [usize; 3],
    minmax: Vec<(f32, f32)>,
    /// 1.0 where the cell is invisible under the current transfer function (f32 for gathers).
    pub empty: Vec<f32>,
}

impl MacroGrid {
    /// Min/max per cell, once per volume.
    pub fn build(vol: &Volume) -> Self {
        let d = vol.dims;
        let cells: [usize; 3] = std::array::from_fn(|a| d[a].div_ceil(CELL));
        let minmax = (0..cells[0] * cells[1] * cells[2])
            .into_par_iter()
            .map(|ci| {
                let c = [ci % cells[0], ci / cells[0] % cells[1], ci / (cells[0] * cells[1])];
                let range = |a: usize| (c[a] * CELL).saturating_sub(1)..=((c[a] + 1) * CELL + 1).min(d[a] - 1);
                let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
                for z in range(2) {
                    for y in range(1) {
                        for x in range(0) {
                            let v = vol.voxel(x, y, z);
                            lo = lo.min(v);
                            hi = hi.max(v);
                        }
                    }
                }
                (lo, hi)
            })
            .collect::<Vec<_>>();
        let n = minmax.len();
        Self { cell: CELL, cells, minmax, empty: vec![0.0; n] }
    }

    /// Re-derives the empty flags for a transfer function (its LUT at the render step).
    pub fn classify(&mut self, lut: &Lut) {
        // A little slack: interpolation may round a hair outside [min, max].
        const SLACK: f32 = 1e-5;
        self.empty
            .par_iter_mut()
            .zip(&self.minmax)
            .for_each(|(e, &(lo, hi))| *e = if lut.is_transparent(lo - SLACK, hi + SLACK) { 1.0 } else { 0.0 });
    }

    pub fn empty_fraction(&self) -> f64 {
        self.empty.iter().filter(|&&e| e > 0.5).count() as f64 / self.empty.len().max(1) as f64
    }

    pub fn bytes(&self) -> usize {
        self.minmax.len() * std::mem::size_of::<(f32, f32)>() + self.empty.len() * 4
    }
}
