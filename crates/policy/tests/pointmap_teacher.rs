//! The pointmap teacher against analytic geometry: a fronto-parallel plane's points, unit rays,
//! planes' normals, and the patch layout.

use policy::pointmap_teacher::{Intrinsics, PointmapTeacher};
use policy::visual_cot::Teacher;
use tch::{Kind, Tensor};

const W: i64 = 16;
const H: i64 = 8;
const F: f64 = 11.5;
const CX: f64 = 8.0;
const CY: f64 = 4.0;

fn teacher(patch: i64) -> PointmapTeacher {
    let intrinsics = Intrinsics {
        width: W,
        height: H,
        focal_px: F,
        cx: CX,
        cy: CY,
    };
    PointmapTeacher::new(intrinsics, patch).unwrap()
}

fn at(t: &Tensor, c: i64, j: i64, i: i64) -> f64 {
    t.double_value(&[c, j, i])
}

#[test]
fn a_fronto_parallel_plane_gives_the_analytic_points() {
    let t = teacher(4);
    let z = 1.0;
    let depth = Tensor::full([1, H, W], z, (Kind::Float, tch::Device::Cpu));
    let points = t.pointmap(&depth).unwrap();
    assert_eq!(points.size(), [3, H, W]);
    for j in 0..H {
        for i in 0..W {
            let x = (i as f64 + 0.5 - CX) / F * z;
            let y = (CY - j as f64 - 0.5) / F * z;
            assert!((at(&points, 0, j, i) - x).abs() < 1e-5, "x at ({i}, {j})");
            assert!((at(&points, 1, j, i) - y).abs() < 1e-5, "y at ({i}, {j})");
            assert!((at(&points, 2, j, i) - z).abs() < 1e-5, "z at ({i}, {j})");
        }
    }
    // a plane twice as far: every point twice as far along its ray
    let far = t.pointmap(&(depth * 2.0)).unwrap();
    let diff = (far - points * 2.0).abs().max().double_value(&[]);
    assert!(diff < 1e-5, "{diff}");
}

#[test]
fn the_rays_are_unit_vectors_along_the_points() {
    let t = teacher(4);
    let rays = t.rays();
    let norms = rays
        .square()
        .sum_dim_intlist([0].as_slice(), false, Kind::Double)
        .sqrt();
    let off = (norms - 1.0).abs().max().double_value(&[]);
    assert!(off < 1e-6, "{off}");
    // the centre-most pixels look nearly straight ahead, the rays point where the points are
    let depth = Tensor::full([1, H, W], 0.7, (Kind::Float, tch::Device::Cpu));
    let points = t.pointmap(&depth).unwrap();
    let length = points
        .square()
        .sum_dim_intlist([0].as_slice(), true, Kind::Float)
        .sqrt();
    let diff = (points / length - rays).abs().max().double_value(&[]);
    assert!(diff < 1e-6, "{diff}");
}

#[test]
fn features_are_patches_of_points_then_rays() {
    let patch = 4;
    let t = teacher(patch);
    assert_eq!(t.dims(), ((H / patch) * (W / patch), 6 * patch * patch));
    // a depth ramp, so every pixel's point differs
    let depth =
        (Tensor::arange(H * W, (Kind::Float, tch::Device::Cpu)) * 0.01 + 0.5).view([1, H, W]);
    let f = t.features(&depth).unwrap();
    assert_eq!(f.size(), [8, 6 * patch * patch]);
    let points = t.pointmap(&depth).unwrap();
    let maps = Tensor::cat(&[points, t.rays().shallow_clone()], 0);
    // patch k = (row r, column c) of the 2×4 grid; value (channel, y, x) at ch·p² + y·p + x
    for k in 0..8 {
        let (r, c) = (k / (W / patch), k % (W / patch));
        for ch in 0..6 {
            for y in 0..patch {
                for x in 0..patch {
                    let want = at(&maps, ch, r * patch + y, c * patch + x);
                    let got = f.double_value(&[k, ch * patch * patch + y * patch + x]);
                    assert!(
                        (got - want).abs() < 1e-6,
                        "patch {k} channel {ch} ({x}, {y})"
                    );
                }
            }
        }
    }
}

/// The z-depth map of the plane `z − slope·x = 1`.
fn tilted_plane(slope: f64) -> Tensor {
    let mut z = Vec::new();
    for _j in 0..H {
        for i in 0..W {
            let u = (i as f64 + 0.5 - CX) / F;
            z.push((1.0 / (1.0 - slope * u)) as f32);
        }
    }
    Tensor::from_slice(&z).view([1, H, W])
}

#[test]
fn normals_of_planes_face_the_camera() {
    let t = teacher(4);
    let flat = Tensor::full([1, H, W], 1.5, (Kind::Float, tch::Device::Cpu));
    let n = PointmapTeacher::normals(&t.pointmap(&flat).unwrap()).unwrap();
    let want = Tensor::from_slice(&[0.0f32, 0.0, -1.0]).view([3, 1, 1]);
    let diff = (&n - &want).abs().max().double_value(&[]);
    assert!(diff < 1e-5, "fronto-parallel: {diff}");
    // z − 0.3 x = 1 has the normal (−0.3, 0, 1), towards the camera (0.3, 0, −1), unit length
    let slope = 0.3;
    let n = PointmapTeacher::normals(&t.pointmap(&tilted_plane(slope)).unwrap()).unwrap();
    let l = (1.0f64 + slope * slope).sqrt();
    let want = Tensor::from_slice(&[(slope / l) as f32, 0.0, (-1.0 / l) as f32]).view([3, 1, 1]);
    let diff = (&n - &want).abs().max().double_value(&[]);
    assert!(diff < 1e-4, "tilted: {diff}");
    // with normals the features gain 3 channels after the rays
    let with = teacher(4).with_normals(true);
    assert_eq!(with.dims(), (8, 9 * 16));
    let f = with.features(&flat).unwrap();
    let nz = f.narrow(1, 8 * 16, 16); // the n_z channel of every patch
    assert!((nz + 1.0).abs().max().double_value(&[]) < 1e-5);
}

#[test]
fn bad_sizes_and_intrinsics_are_errors() {
    let base = Intrinsics {
        width: W,
        height: H,
        focal_px: F,
        cx: CX,
        cy: CY,
    };
    assert!(
        PointmapTeacher::new(base, 3).is_err(),
        "3 does not divide 16x8"
    );
    let flat = Intrinsics {
        focal_px: 0.0,
        ..base
    };
    let e = PointmapTeacher::new(flat, 4).err().unwrap().to_string();
    assert!(e.contains("focal_px"), "{e}");
    let wrong = Tensor::zeros([1, 4, 4], (Kind::Float, tch::Device::Cpu));
    assert!(teacher(4).features(&wrong).is_err());
}
