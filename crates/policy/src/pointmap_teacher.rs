//! The geometric visual-CoT teacher: per patch, where in 3-D the surface each pixel sees is, and
//! the ray the pixel looks along — the geometry Depth Anything 3's features encode (depth and
//! camera rays), computed exactly from a depth map and the camera's pinhole intrinsics.
//!
//! Camera frame: x right, y up, z forward, metres. Pixel (i, j) (column, row; centres at
//! half-integers) looks along `d = ((i + 0.5 − cx) / f, (cy − j − 0.5) / f, 1)`; its depth is the
//! z of the point it sees, so the point is `depth · d` and the unit ray `d / |d|`. Optionally
//! the surface normals, from the pointmap's finite differences.

use crate::visual_cot::Teacher;
use crate::{PolicyError, Result};
use tch::{Device, Kind, Tensor};

/// A pinhole camera's intrinsics, in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub width: i64,
    pub height: i64,
    pub focal_px: f64,
    pub cx: f64,
    pub cy: f64,
}

/// Depth map `[1, H, W]` (metres, z-depth) → F ∈ R^{P × Cp²}: per `patch × patch` tile, the
/// tile's points (x, y, z), unit rays (r_x, r_y, r_z) and, with normals, unit surface normals
/// (n_x, n_y, n_z), channel-major as `im2col` lays them out (the p² values of x, then of y, ...;
/// row-major within a tile), like [`crate::visual_cot::DepthPatchTeacher`] with one channel.
pub struct PointmapTeacher {
    patch: i64,
    normals: bool,
    intrinsics: Intrinsics,
    /// `[3, H, W]` the rays with unit z (a point is depth times this).
    directions: Tensor,
    /// `[3, H, W]` the unit rays.
    rays: Tensor,
}

impl PointmapTeacher {
    /// The version of what [`PointmapTeacher::features`] computes: raised whenever a change to
    /// this code gives other features for the same depth map, so caches of the old ones are
    /// rebuilt.
    pub const OUTPUT_VERSION: u64 = 1;

    /// Channels per pixel: the point (3) and the unit ray (3), and the normal (3) with
    /// `normals`.
    pub fn channels(normals: bool) -> i64 {
        if normals {
            9
        } else {
            6
        }
    }

    /// Points and rays; [`PointmapTeacher::with_normals`] adds the normals.
    pub fn new(intrinsics: Intrinsics, patch: i64) -> Result<Self> {
        let Intrinsics {
            width,
            height,
            focal_px,
            cx,
            cy,
        } = intrinsics;
        if patch <= 0 || width < 2 || height < 2 || height % patch != 0 || width % patch != 0 {
            return Err(PolicyError::config(
                "teacher patch",
                format!("{patch} must divide the depth map size {height}x{width}"),
            ));
        }
        if !(focal_px.is_finite() && focal_px > 0.0 && cx.is_finite() && cy.is_finite()) {
            return Err(PolicyError::config(
                "teacher intrinsics",
                format!("focal_px {focal_px}, cx {cx}, cy {cy}: need a finite focal_px > 0"),
            ));
        }
        let opts = (Kind::Double, Device::Cpu);
        let u = Tensor::f_arange(width, opts)?
            .f_add_scalar(0.5 - cx)?
            .f_div_scalar(focal_px)?
            .f_view([1, width])?
            .f_expand([height, width], false)?;
        let v = Tensor::f_arange(height, opts)?
            .f_neg()?
            .f_add_scalar(cy - 0.5)?
            .f_div_scalar(focal_px)?
            .f_view([height, 1])?
            .f_expand([height, width], false)?;
        let one = Tensor::f_ones([height, width], opts)?;
        let directions = Tensor::f_stack(&[u, v, one], 0)?; // [3, H, W]
        let length = directions
            .f_square()?
            .f_sum_dim_intlist([0].as_slice(), true, Kind::Double)?
            .f_sqrt()?;
        let rays = directions.f_div(&length)?.f_to_kind(Kind::Float)?;
        Ok(Self {
            patch,
            normals: false,
            intrinsics,
            directions: directions.f_to_kind(Kind::Float)?,
            rays,
        })
    }

    /// The same teacher with (or without) the normal channels.
    pub fn with_normals(self, normals: bool) -> Self {
        Self { normals, ..self }
    }

    pub fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }

    /// `[3, H, W]` unit ray of every pixel.
    pub fn rays(&self) -> &Tensor {
        &self.rays
    }

    /// `[3, H, W]` camera-frame points (x, y, z) of a `[1, H, W]` z-depth map.
    pub fn pointmap(&self, depth: &Tensor) -> Result<Tensor> {
        let (h, w) = (self.intrinsics.height, self.intrinsics.width);
        if depth.size() != [1, h, w] {
            return Err(PolicyError::input(format!(
                "pointmap teacher expects a [1, {h}, {w}] depth map, got {:?}",
                depth.size()
            )));
        }
        let d = depth.f_to_kind(Kind::Float)?;
        Ok(self.directions.f_to_device(d.device())?.f_mul(&d)?)
    }

    /// `[3, H, W]` unit surface normals of a `[3, H, W]` pointmap, facing the camera: the cross
    /// product of the forward differences to the next column and the next row (the last column
    /// and row repeat the one before). Zero where the two are parallel; across a depth edge
    /// they are the normal of the jump, not of either surface.
    pub fn normals(points: &Tensor) -> Result<Tensor> {
        let forward = |dim: i64| -> Result<Tensor> {
            let n = points.size()[dim as usize];
            let diff = points
                .f_narrow(dim, 1, n - 1)?
                .f_sub(&points.f_narrow(dim, 0, n - 1)?)?;
            let last = diff.f_narrow(dim, n - 2, 1)?;
            Ok(Tensor::f_cat(&[diff, last], dim)?)
        };
        let (di, dj) = (forward(2)?, forward(1)?);
        let c = |t: &Tensor, k: i64| t.f_select(0, k);
        let (ax, ay, az) = (c(&di, 0)?, c(&di, 1)?, c(&di, 2)?);
        let (bx, by, bz) = (c(&dj, 0)?, c(&dj, 1)?, c(&dj, 2)?);
        // columns run along +x and rows along −y, so di × dj faces the camera (−z)
        let n = Tensor::f_stack(
            &[
                ay.f_mul(&bz)?.f_sub(&az.f_mul(&by)?)?,
                az.f_mul(&bx)?.f_sub(&ax.f_mul(&bz)?)?,
                ax.f_mul(&by)?.f_sub(&ay.f_mul(&bx)?)?,
            ],
            0,
        )?;
        let length = n
            .f_square()?
            .f_sum_dim_intlist([0].as_slice(), true, Kind::Float)?
            .f_sqrt()?
            .f_clamp_min(1e-12)?;
        Ok(n.f_div(&length)?)
    }
}

impl Teacher for PointmapTeacher {
    fn dims(&self) -> (i64, i64) {
        let Intrinsics { width, height, .. } = self.intrinsics;
        (
            (height / self.patch) * (width / self.patch),
            Self::channels(self.normals) * self.patch * self.patch,
        )
    }

    fn features(&self, depth: &Tensor) -> Result<Tensor> {
        let _guard = tch::no_grad_guard();
        let points = self.pointmap(depth)?;
        let rays = self.rays.f_to_device(points.device())?;
        let p = self.patch;
        let mut maps = vec![points.shallow_clone(), rays];
        if self.normals {
            maps.push(Self::normals(&points)?);
        }
        let tiles =
            Tensor::f_cat(&maps, 0)?
                .f_unsqueeze(0)?
                .f_im2col([p, p], [1, 1], [0, 0], [p, p])?; // [1, Cp², P]
        Ok(tiles.f_squeeze_dim(0)?.f_transpose(0, 1)?.f_contiguous()?)
    }
}
