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
/// Macro cells per coarse cell, per axis: the second level of the min/max tree. A coarse cell's
/// min/max is its macro cells' (margins included, so it covers the voxels its samples read, as a
/// macro cell does), and it is empty when the transfer function hides that whole range. So a
/// ray crosses a large empty region in one jump, not one per macro cell, and the image is
/// unchanged: sampled or pre-integrated, every value a skipped piece could take lies in the range.
pub const COARSE: usize = 4;

/// A grid to start from: an earlier time step's, with the volume it was built for.
pub type GridSeed<'a> = Option<(&'a MacroGrid, &'a Volume)>;

/// Builds `vol`'s grid, from `seed` where one is given; returns it with the cells computed.
pub fn build_seeded(vol: &Volume, seed: GridSeed<'_>) -> (MacroGrid, usize) {
    match seed {
        Some((g, prev)) => g.rebuild(prev, vol),
        None => {
            let g = MacroGrid::build(vol);
            let n = g.cell_count();
            (g, n)
        }
    }
}

pub struct MacroGrid {
    pub cell: usize,
    pub cells: [usize; 3],
    minmax: Vec<(f32, f32)>,
    /// 1.0 where the cell is invisible under the current transfer function, 2.0 where its
    /// coarse cell is too (f32 for gathers: one gather answers both levels).
    pub empty: Vec<f32>,
    /// The coarse level ([`COARSE`]): cells per axis, and their min/max.
    pub coarse_cells: [usize; 3],
    coarse_minmax: Vec<(f32, f32)>,
}

/// The value of [`MacroGrid::empty`] for a macro cell whose coarse cell is empty.
pub const COARSE_EMPTY: f32 = 2.0;

/// The coarse level's min/max from the macro cells': each coarse cell's children's extremes.
fn coarse_minmax(cells: [usize; 3], minmax: &[(f32, f32)]) -> ([usize; 3], Vec<(f32, f32)>) {
    let coarse: [usize; 3] = std::array::from_fn(|a| cells[a].div_ceil(COARSE));
    let mut out = vec![(f32::INFINITY, f32::NEG_INFINITY); coarse[0] * coarse[1] * coarse[2]];
    for z in 0..cells[2] {
        for y in 0..cells[1] {
            for x in 0..cells[0] {
                let (lo, hi) = minmax[x + cells[0] * (y + cells[1] * z)];
                let o = &mut out[x / COARSE + coarse[0] * (y / COARSE + coarse[1] * (z / COARSE))];
                *o = (o.0.min(lo), o.1.max(hi));
            }
        }
    }
    (coarse, out)
}

/// Both levels' flags, in the macro cells' (see [`MacroGrid::empty`]).
fn flags(
    lut: &Lut,
    cells: [usize; 3],
    minmax: &[(f32, f32)],
    coarse: [usize; 3],
    coarse_minmax: &[(f32, f32)],
) -> Vec<f32> {
    let coarse_empty: Vec<bool> = coarse_minmax.par_iter().map(|&(lo, hi)| invisible(lut, lo, hi)).collect();
    minmax
        .par_iter()
        .enumerate()
        .map(|(ci, &(lo, hi))| {
            let c = [ci % cells[0] / COARSE, ci / cells[0] % cells[1] / COARSE, ci / (cells[0] * cells[1]) / COARSE];
            // The coarse range holds the cell's, so an empty coarse cell has only empty cells.
            if coarse_empty.get(c[0] + coarse[0] * (c[1] + coarse[1] * c[2])) == Some(&true) {
                COARSE_EMPTY
            } else if invisible(lut, lo, hi) {
                1.0
            } else {
                0.0
            }
        })
        .collect()
}

/// The voxels cell `ci` covers, per axis (one voxel of margin each side, see the module note).
fn cell_ranges(d: [usize; 3], cells: [usize; 3], ci: usize) -> [std::ops::RangeInclusive<usize>; 3] {
    let c = [ci % cells[0], ci / cells[0] % cells[1], ci / (cells[0] * cells[1])];
    std::array::from_fn(|a| (c[a] * CELL).saturating_sub(1)..=((c[a] + 1) * CELL + 1).min(d[a] - 1))
}

fn cell_minmax(vol: &Volume, cells: [usize; 3], ci: usize) -> (f32, f32) {
    cell_minmax_of(vol.dims, cells, ci, |x, y, z| vol.voxel(x, y, z))
}

/// Min/max over cell `ci` of a volume of `dims`, its voxels read by `value`.
#[inline]
fn cell_minmax_of(
    dims: [usize; 3],
    cells: [usize; 3],
    ci: usize,
    value: impl Fn(usize, usize, usize) -> f32,
) -> (f32, f32) {
    let [xs, ys, zs] = cell_ranges(dims, cells, ci);
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for z in zs {
        for y in ys.clone() {
            for x in xs.clone() {
                let v = value(x, y, z);
                lo = lo.min(v);
                hi = hi.max(v);
            }
        }
    }
    (lo, hi)
}

/// Whether a cell of values in [lo, hi] shows nothing under `lut`.
fn invisible(lut: &Lut, lo: f32, hi: f32) -> bool {
    // A little slack: interpolation may round a hair outside [min, max].
    const SLACK: f32 = 1e-5;
    lut.is_transparent(lo - SLACK, hi + SLACK)
}

/// The empty flags [`MacroGrid::classify`] gives the cells whose raw min/max are `raw`
/// ([`layer_minmax_raw`]), values mapped by `normalization` (the volume's
/// [`Volume::normalization`]). The same flags as the whole volume's grid: the map is
/// monotonic, so the mapped extremes are the extremes of the mapped values, bit for bit.
pub fn empty_cells(raw: &[(f32, f32)], normalization: (f32, f32), lut: &Lut) -> Vec<bool> {
    let (scale, offset) = normalization;
    raw.par_iter().map(|&(lo, hi)| invisible(lut, lo * scale + offset, hi * scale + offset)).collect()
}

/// Cells per axis of a volume of `dims`.
pub fn cells_for(dims: [usize; 3]) -> [usize; 3] {
    std::array::from_fn(|a| dims[a].div_ceil(CELL))
}

/// The z slices that layer `k` of cells (all cells with z index `k`) reads, margins included,
/// in a volume of `dims`.
pub fn layer_slices(dims: [usize; 3], k: usize) -> std::ops::Range<usize> {
    (k * CELL).saturating_sub(1)..((k + 1) * CELL + 2).min(dims[2])
}

/// The raw min/max (before any value mapping) of the cells of layer `k` of a volume of
/// `dims`, in cell order, from `slab`: that volume's whole rows and slices from z = `z0`, which
/// hold [`layer_slices`]. A volume too large for one process is classified so, one layer at
/// a time ([`empty_cells`]).
pub fn layer_minmax_raw(slab: &Volume, dims: [usize; 3], z0: usize, k: usize) -> Vec<(f32, f32)> {
    let cells = cells_for(dims);
    let per_layer = cells[0] * cells[1];
    (k * per_layer..(k + 1) * per_layer)
        .into_par_iter()
        .map(|ci| cell_minmax_of(dims, cells, ci, |x, y, z| slab.data.raw(slab.index(x, y, z - z0))))
        .collect()
}

impl MacroGrid {
    /// Min/max per cell, once per volume.
    pub fn build(vol: &Volume) -> Self {
        let cells = Self::cells_of(vol);
        let minmax =
            (0..cells[0] * cells[1] * cells[2]).into_par_iter().map(|ci| cell_minmax(vol, cells, ci)).collect();
        Self::with(cells, minmax)
    }

    /// The grid of `vol`, a later time step of `prev_vol` whose grid is `self`: cells whose
    /// voxels are byte for byte unchanged keep their min/max, the rest are computed again.
    /// Returns the grid and how many cells were computed (all of them where the two volumes
    /// differ in size, type or value mapping).
    pub fn rebuild(&self, prev_vol: &Volume, vol: &Volume) -> (Self, usize) {
        let cells = Self::cells_of(vol);
        let same_mapping = prev_vol.dims == vol.dims
            && prev_vol.data.dtype() == vol.data.dtype()
            && prev_vol.scale == vol.scale
            && prev_vol.offset == vol.offset
            && cells == self.cells;
        if !same_mapping {
            let g = Self::build(vol);
            let n = g.minmax.len();
            return (g, n);
        }
        let made: Vec<((f32, f32), bool)> = (0..cells[0] * cells[1] * cells[2])
            .into_par_iter()
            .map(|ci| {
                let [xs, ys, zs] = cell_ranges(vol.dims, cells, ci);
                let (x0, len) = (*xs.start(), xs.end() - xs.start() + 1);
                let same = zs.clone().all(|z| {
                    ys.clone().all(|y| {
                        let i = vol.index(x0, y, z);
                        prev_vol.data.same_run(&vol.data, i, len)
                    })
                });
                if same {
                    (self.minmax[ci], false)
                } else {
                    (cell_minmax(vol, cells, ci), true)
                }
            })
            .collect();
        let rebuilt = made.iter().filter(|m| m.1).count();
        (Self::with(cells, made.into_iter().map(|m| m.0).collect()), rebuilt)
    }

    fn cells_of(vol: &Volume) -> [usize; 3] {
        cells_for(vol.dims)
    }

    fn with(cells: [usize; 3], minmax: Vec<(f32, f32)>) -> Self {
        let n = minmax.len();
        let (coarse_cells, coarse_minmax) = coarse_minmax(cells, &minmax);
        Self { cell: CELL, cells, minmax, empty: vec![0.0; n], coarse_cells, coarse_minmax }
    }

    pub fn cell_count(&self) -> usize {
        self.minmax.len()
    }

    /// Re-derives the empty flags for a transfer function (its LUT at the render step).
    pub fn classify(&mut self, lut: &Lut) {
        self.empty = flags(lut, self.cells, &self.minmax, self.coarse_cells, &self.coarse_minmax);
    }

    /// A copy for `lut` that only skips: its empty flags, not the min/max they came from.
    pub fn classified(&self, lut: &Lut) -> MacroGrid {
        MacroGrid {
            cell: self.cell,
            cells: self.cells,
            minmax: Vec::new(),
            empty: flags(lut, self.cells, &self.minmax, self.coarse_cells, &self.coarse_minmax),
            coarse_cells: self.coarse_cells,
            coarse_minmax: Vec::new(),
        }
    }

    /// Share of macro cells in an empty coarse cell.
    pub fn coarse_empty_fraction(&self) -> f64 {
        self.empty.iter().filter(|&&e| e == COARSE_EMPTY).count() as f64 / self.empty.len().max(1) as f64
    }

    pub fn empty_fraction(&self) -> f64 {
        self.empty.iter().filter(|&&e| e > 0.5).count() as f64 / self.empty.len().max(1) as f64
    }

    pub fn bytes(&self) -> usize {
        (self.minmax.len() + self.coarse_minmax.len()) * std::mem::size_of::<(f32, f32)>() + self.empty.len() * 4
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::VoxelData;

    fn vol(data: Vec<u16>, dims: [usize; 3]) -> Volume {
        let mut v = Volume::new("t", "t", dims, [1.0; 3], VoxelData::U16(data)).unwrap();
        v.set_value_range([0.0, 1000.0]);
        v
    }

    /// Cells classified a layer at a time, each layer from a slab holding only its slices (as
    /// MPI ranks do), get the whole volume's flags, for transfer functions that empty different
    /// cells: odd dims, a last layer of one slice, and a value mapping that is not the identity.
    #[test]
    fn cells_classified_from_slabs_are_the_whole_volumes() {
        let dims = [37, 20, 25];
        let n = dims[0] * dims[1] * dims[2];
        // A ramp in z with noise: a cell layer spans 0.4 of the range, so each level
        // empties a different number of layers (one at 0.45, two at 0.8).
        let level = |i: usize| (i / (dims[0] * dims[1]) * 40 + i % 7) as u16;
        let v = vol((0..n).map(level).collect(), dims);
        let mut raw = vec![];
        for k in 0..cells_for(dims)[2] {
            let zs = layer_slices(dims, k);
            let z0 = zs.start;
            let slab = v.crop(&[0..dims[0], 0..dims[1], zs]).unwrap();
            raw.extend(layer_minmax_raw(&slab, dims, z0, k));
        }
        let mut whole = MacroGrid::build(&v);
        assert_eq!((whole.cells, raw.len()), ([5, 3, 4], 5 * 3 * 4));
        for (level, layers) in [("iso:0.45", 1), ("iso:0.8", 2)] {
            let lut = crate::RenderSettings::default().lut(&crate::TransferFunction::from_spec(level).unwrap());
            whole.classify(&lut);
            let flags = empty_cells(&raw, v.normalization(), &lut);
            let want: Vec<bool> = whole.empty.iter().map(|&e| e > 0.5).collect();
            assert_eq!(want.iter().filter(|&&e| e).count(), layers * 5 * 3, "{level}");
            assert_eq!(flags, want, "{level}");
        }
    }

    /// A later step changed in one small block: the seeded grid equals a fresh build of it,
    /// cell for cell, and computed only the cells whose voxels (margins included) changed.
    #[test]
    fn a_seeded_grid_is_a_fresh_build_computing_only_changed_cells() {
        let dims = [37, 20, 29];
        let n = dims[0] * dims[1] * dims[2];
        let a: Vec<u16> = (0..n).map(|i| ((i * 7919) % 1000) as u16).collect();
        let mut b = a.clone();
        // Voxels x 10..=12, y 3, z 17. Cell c reads voxels 8c − 1 ..= 8c + 9.
        for x in 10..=12 {
            b[x + dims[0] * (3 + dims[1] * 17)] = 999;
        }
        let (va, vb) = (vol(a, dims), vol(b, dims));
        let ga = MacroGrid::build(&va);
        let (seeded, computed) = ga.rebuild(&va, &vb);
        let fresh = MacroGrid::build(&vb);
        assert_eq!(seeded.cells, fresh.cells);
        assert!(seeded.minmax == fresh.minmax, "the seeded grid differs from a fresh build");
        // x: cell 1 (7..=17) only; y: cell 0 (0..=9) only; z: cells 1 (7..=17) and 2 (15..=25).
        assert_eq!(computed, 2, "of {}", fresh.cell_count());
        // Unchanged: nothing computed. Another value mapping: everything.
        assert_eq!(ga.rebuild(&va, &va).1, 0);
        let mut vc = vb.clone();
        vc.set_value_range([0.0, 500.0]);
        let (g, all) = ga.rebuild(&va, &vc);
        assert_eq!(all, g.cell_count());
        assert!(g.minmax == MacroGrid::build(&vc).minmax);
    }
}
