//! Bricks of a sort-last renderer: the k-d tree's bricks read alone from raw, NRRD (attached
//! and detached) and NIfTI files give exactly the voxels of the whole volume in their held box.

use render_backend::bricks::{KdTree, Region};
use render_backend::io::{self, LoadOptions, NrrdEncoding};
use render_backend::{Volume, VolumeError, VoxelData};
use voxwarp_tests::scratch_dir;

const DIMS: [usize; 3] = [37, 20, 29];

/// Every voxel a different value (mod 2¹⁶), so a misplaced row shows.
fn volume() -> Volume {
    let n = DIMS.iter().product::<usize>();
    let data = (0..n).map(|i| (i * 7 + 3) as u16).collect();
    Volume::new("b", "b", DIMS, [0.5, 0.75, 1.25], VoxelData::U16(data)).unwrap()
}

fn crop(v: &Volume, r: &Region) -> Vec<u16> {
    match v.crop(r).unwrap().data {
        VoxelData::U16(d) => d,
        _ => unreachable!("u16"),
    }
}

#[test]
fn each_brick_reads_exactly_its_voxels_from_every_format() {
    let dir = scratch_dir("bricks");
    let v = volume();
    let files = [dir.join("b.raw"), dir.join("b.nrrd"), dir.join("d.nhdr"), dir.join("b.nii")];
    io::save_raw(&v, &files[0]).unwrap();
    io::save_nrrd(&v, &files[1], NrrdEncoding::Raw).unwrap();
    io::save_nrrd(&v, &files[2], NrrdEncoding::Raw).unwrap();
    io::save_nifti(&v, &files[3]).unwrap();
    let opts = LoadOptions::default();
    for n in [2, 3, 5, 8] {
        let t = KdTree::build(DIMS, n, &|r: &Region| r.iter().map(|a| a.len() as u64).product()).unwrap();
        for f in &files {
            assert_eq!(io::volume_dims(f, &opts).unwrap(), DIMS);
            for b in &t.bricks {
                let got = io::read_brick(f, &b.held, &opts).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
                assert_eq!(got.dims, std::array::from_fn(|a| b.held[a].len()));
                assert_eq!(got.spacing, v.spacing);
                let VoxelData::U16(d) = &got.data else { panic!("u16") };
                assert!(*d == crop(&v, &b.held), "{}: brick {:?} differs", f.display(), b.held);
            }
        }
    }
    // Whole rows (one read per slab) and a single voxel.
    for r in [[0..37, 4..9, 3..4], [36..37, 19..20, 28..29]] {
        let got = io::read_brick(&files[1], &r, &opts).unwrap();
        let VoxelData::U16(d) = &got.data else { panic!("u16") };
        assert!(*d == crop(&v, &r), "{r:?}");
    }
}

#[test]
fn a_brick_outside_the_volume_or_of_a_compressed_file_is_refused() {
    let dir = scratch_dir("bricks-bad");
    let v = volume();
    let opts = LoadOptions::default();
    let nrrd = dir.join("b.nrrd");
    io::save_nrrd(&v, &nrrd, NrrdEncoding::Raw).unwrap();
    let e = io::read_brick(&nrrd, &[0..38, 0..20, 0..29], &opts).unwrap_err().to_string();
    assert!(e.contains("not inside the volume's 37×20×29"), "{e}");
    let e = io::read_brick(&nrrd, &[3..3, 0..20, 0..29], &opts).unwrap_err().to_string();
    assert!(e.contains("not inside"), "{e}");
    let gz = dir.join("g.nrrd");
    io::save_nrrd(&v, &gz, NrrdEncoding::Gzip).unwrap();
    let e = io::read_brick(&gz, &[0..4, 0..4, 0..4], &opts).unwrap_err();
    assert!(matches!(e, VolumeError::Unsupported { .. }) && e.to_string().contains("gzip"), "{e}");
    // A file cut short by one voxel: a brick that ends at the last voxel is refused before
    // reading, with the sizes; one that ends before it still reads (only its bytes are read).
    let raw = dir.join("b.raw");
    io::save_raw(&v, &raw).unwrap();
    let b = std::fs::read(&raw).unwrap();
    std::fs::write(&raw, &b[..b.len() - 2]).unwrap();
    let e = io::read_brick(&raw, &[30..37, 10..20, 20..29], &opts).unwrap_err();
    assert!(matches!(e, VolumeError::Truncated { .. }), "{e}");
    let got = io::read_brick(&raw, &[0..36, 10..20, 20..29], &opts).unwrap();
    let VoxelData::U16(d) = &got.data else { panic!("u16") };
    assert!(*d == crop(&v, &[0..36, 10..20, 20..29]));
    // The cap applies to the brick.
    let capped = LoadOptions { max_bytes: 1000, confine: None };
    assert!(io::read_brick(&nrrd, &[0..10, 0..10, 0..4], &capped).is_ok(), "800 bytes fit");
    let e = io::read_brick(&nrrd, &[0..10, 0..10, 0..6], &capped).unwrap_err();
    assert!(matches!(e, VolumeError::TooLarge { .. }), "{e}");
}

/// Balanced for the transfer function: a ball in one corner of a 64³ box, shown by an iso
/// TF. The four bricks split the ball's macro cells, not the box: each owns close to a
/// quarter of the non-empty cells' voxels, where halving the box would give one brick all.
#[test]
fn bricks_balance_the_visible_voxels_of_the_transfer_function() {
    use render_backend::grid::MacroGrid;
    use render_backend::raycast::RenderSettings;
    use render_backend::TransferFunction;
    let n = 64;
    let data = (0..n * n * n)
        .map(|i| {
            let p = [i % n, (i / n) % n, i / (n * n)].map(|c| c as f64 - 12.0);
            if (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() < 10.0 {
                200u8
            } else {
                0
            }
        })
        .collect();
    let v = Volume::new("ball", "ball", [n; 3], [1.0; 3], VoxelData::U8(data)).unwrap();
    let mut grid = MacroGrid::build(&v);
    grid.classify(&RenderSettings::default().lut(&TransferFunction::from_spec("iso:0.3").unwrap()));
    let t = KdTree::for_grid(v.dims, &grid, 4).unwrap();
    let cell = grid.cell;
    let visible = |r: &Region| -> u64 {
        let mut s = 0;
        for z in r[2].clone() {
            for y in r[1].clone() {
                for x in r[0].clone() {
                    let c = x / cell + grid.cells[0] * (y / cell + grid.cells[1] * (z / cell));
                    s += (grid.empty[c] < 0.5) as u64;
                }
            }
        }
        s
    };
    let total = visible(&[0..n, 0..n, 0..n]);
    assert!(total > 0 && total < (n * n * n) as u64 / 8, "{total}");
    for b in &t.bricks {
        let w = visible(&b.owned);
        // Measured: exactly a quarter each (3456 of 13824: the 24³ of visible cells split at
        // voxel planes). A split of the box, not the cells, gives one brick all 13824.
        assert!(w.abs_diff(total / 4) <= total / 20, "a brick shows {w} of {total}: {:?}", b.owned);
    }
}
