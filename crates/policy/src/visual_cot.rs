//! Visual chain of thought (paper §3.2): learnable spatial queries Q_spatial ∈ R^{P×d_t}
//! cross-attend to projections of H_vis (keys and values, d_vlm → d_t) and reconstruct the frozen
//! teacher's dense features F ∈ R^{P×d_t}: F̂ = MHA(Q_spatial, P_k(H_vis), P_v(H_vis)),
//! L_vis = MSE(F̂, F).

use crate::{PolicyError, Result};
use models::nn::{self, weight_init, Linear};
use tch::nn::Path;
use tch::{Kind, Reduction, Tensor};

/// A frozen source of dense features for an image: Depth Anything 3, patchified simulator
/// depth, or a test teacher. `F = features(image)` is `[P, d_t]`.
pub trait Teacher {
    /// (P, d_t): patches and feature width.
    fn dims(&self) -> (i64, i64);
    /// Features of one image given as `[3, H, W]` f32 in [0, 1] (or `[1, H, W]` depth).
    fn features(&self, image: &Tensor) -> Result<Tensor>;
}

/// The projector of the visual CoT.
#[derive(Debug)]
pub struct VisualCotHead {
    /// `[P, d_t]`
    q_spatial: Tensor,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    heads: i64,
    patches: i64,
    teacher_dim: i64,
}

impl VisualCotHead {
    pub fn new(p: Path, vlm_dim: i64, patches: i64, teacher_dim: i64, heads: i64) -> Result<Self> {
        if heads <= 0 || teacher_dim % heads != 0 {
            return Err(PolicyError::config(
                "visual_cot_heads",
                format!("{heads} heads do not divide the teacher width {teacher_dim}"),
            ));
        }
        if patches <= 0 {
            return Err(PolicyError::config(
                "teacher patches",
                format!("must be positive, got {patches}"),
            ));
        }
        Ok(Self {
            // normal(0, 0.02), zeros under skip_init
            q_spatial: p.f_var("q_spatial", &[patches, teacher_dim], weight_init())?,
            k_proj: Linear::new(&p / "k_proj", vlm_dim, teacher_dim, true)?,
            v_proj: Linear::new(&p / "v_proj", vlm_dim, teacher_dim, true)?,
            o_proj: Linear::new(&p / "o_proj", teacher_dim, teacher_dim, true)?,
            heads,
            patches,
            teacher_dim,
        })
    }

    /// F̂ `[B, P, d_t]` from H_vis `[B, M, d_vlm]`.
    pub fn forward(&self, h_vis: &Tensor) -> Result<Tensor> {
        let b = h_vis.size()[0];
        let m = h_vis.size()[1];
        let hd = self.teacher_dim / self.heads;
        let split = |t: Tensor, len: i64| t.f_view([b, len, self.heads, hd])?.f_transpose(1, 2);
        let q = split(
            self.q_spatial
                .f_unsqueeze(0)?
                .f_expand([b, self.patches, self.teacher_dim], false)?,
            self.patches,
        )?;
        let k = split(self.k_proj.forward(h_vis)?, m)?;
        let v = split(self.v_proj.forward(h_vis)?, m)?;
        let out = nn::attend(&q, &k, &v, None, (hd as f64).powf(-0.5))?;
        let out = out
            .f_transpose(1, 2)?
            .f_reshape([b, self.patches, self.teacher_dim])?;
        Ok(self.o_proj.forward(&out)?)
    }

    /// L_vis = MSE(F̂, F) over all patches and channels.
    pub fn loss(&self, h_vis: &Tensor, teacher_features: &Tensor) -> Result<Tensor> {
        let predicted = self.forward(h_vis)?;
        if predicted.size() != teacher_features.size() {
            return Err(PolicyError::input(format!(
                "teacher features have shape {:?}, the visual CoT predicts {:?}",
                teacher_features.size(),
                predicted.size()
            )));
        }
        // in f32 whatever the model computes in: a bf16 mean of squares loses the small terms
        Ok(predicted
            .f_to_kind(Kind::Float)?
            .f_mse_loss(&teacher_features.f_to_kind(Kind::Float)?, Reduction::Mean)?)
    }
}

/// A deterministic stand-in teacher for tests: average-pools the image into a `g × g` grid and
/// maps each cell's channels through a fixed random matrix (seeded), so features depend on image
/// content and position like a real encoder's, without weights to download.
pub struct PooledProjectionTeacher {
    grid: i64,
    projection: Tensor,
}

impl PooledProjectionTeacher {
    pub fn new(grid: i64, channels: i64, dim: i64, seed: i64) -> Result<Self> {
        // a fixed pseudo-random matrix from a formula, so building a teacher never touches the
        // global RNG that seeds the policy's weights
        let k = Tensor::f_arange(channels * dim, (Kind::Float, tch::Device::Cpu))?;
        let projection = k
            .f_mul_scalar(12.9898)?
            .f_add_scalar(seed as f64 * 78.233)?
            .f_sin()?
            .f_mul_scalar(2.0)?
            .f_view([channels, dim])?;
        Ok(Self { grid, projection })
    }
}

impl Teacher for PooledProjectionTeacher {
    fn dims(&self) -> (i64, i64) {
        (self.grid * self.grid, self.projection.size()[1])
    }

    fn features(&self, image: &Tensor) -> Result<Tensor> {
        let _guard = tch::no_grad_guard();
        let c = self.projection.size()[0];
        if image.dim() != 3 || image.size()[0] != c {
            return Err(PolicyError::input(format!(
                "teacher expects a [{c}, H, W] image, got {:?}",
                image.size()
            )));
        }
        let pooled = image
            .f_to_kind(Kind::Float)?
            .f_unsqueeze(0)?
            .f_adaptive_avg_pool2d([self.grid, self.grid])?; // [1, C, g, g]
        let cells = pooled
            .f_flatten(2, 3)?
            .f_squeeze_dim(0)?
            .f_transpose(0, 1)?; // [P, C]
        Ok(cells
            .f_matmul(&self.projection.f_to_device(image.device())?)?
            .f_tanh()?)
    }
}

/// The simulator's depth as the teacher (when no Depth Anything 3 weights are available): the
/// depth map cut into `patch × patch` tiles, each flattened — F ∈ R^{(H/p)(W/p) × p²}, in metres.
pub struct DepthPatchTeacher {
    patch: i64,
    height: i64,
    width: i64,
}

impl DepthPatchTeacher {
    /// The version of what [`DepthPatchTeacher::features`] computes: raised whenever a change
    /// to this code gives other features for the same depth map, so caches of the old ones
    /// are rebuilt.
    pub const OUTPUT_VERSION: u64 = 1;

    pub fn new(height: i64, width: i64, patch: i64) -> Result<Self> {
        if patch <= 0 || height % patch != 0 || width % patch != 0 {
            return Err(PolicyError::config(
                "teacher patch",
                format!("{patch} must divide the depth map size {height}x{width}"),
            ));
        }
        Ok(Self {
            patch,
            height,
            width,
        })
    }
}

impl Teacher for DepthPatchTeacher {
    fn dims(&self) -> (i64, i64) {
        (
            (self.height / self.patch) * (self.width / self.patch),
            self.patch * self.patch,
        )
    }

    fn features(&self, depth: &Tensor) -> Result<Tensor> {
        let _guard = tch::no_grad_guard();
        if depth.size() != [1, self.height, self.width] {
            return Err(PolicyError::input(format!(
                "depth teacher expects [1, {}, {}], got {:?}",
                self.height,
                self.width,
                depth.size()
            )));
        }
        let p = self.patch;
        let tiles = depth.f_to_kind(Kind::Float)?.f_unsqueeze(0)?.f_im2col(
            [p, p],
            [1, 1],
            [0, 0],
            [p, p],
        )?; // [1, p², P]
        Ok(tiles.f_squeeze_dim(0)?.f_transpose(0, 1)?.f_contiguous()?)
    }
}
