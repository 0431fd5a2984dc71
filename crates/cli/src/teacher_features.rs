//! `dualcot teacher-features`: one image through a visual-CoT teacher, the dense features (and
//! what produced them) to a safetensors file, for inspection.

use anyhow::{bail, Context, Result};
use models::checkpoint::save_safetensors;
use models::da3::{Da3Preprocessor, ResizeMethod};
use models::pipeline::{parse_device, parse_dtype};
use models::processor::load_image;
use policy::da3_teacher::{Da3Teacher, Da3TeacherConfig};
use policy::visual_cot::{DepthPatchTeacher, Teacher};
use std::path::PathBuf;
use std::time::Instant;
use tch::{Device, Tensor};

#[derive(clap::Args)]
pub struct Args {
    /// da3 (Depth Anything 3 on an RGB image) or depth (a depth image packed as 16-bit mm in
    /// R/G, as `dualcot sim record` writes it).
    #[arg(long)]
    pub teacher: String,
    /// DA3 checkpoint directory (config.json + model.safetensors).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// PNG or JPEG image.
    #[arg(long)]
    pub image: PathBuf,
    /// Output safetensors: features [P, d_t] f32, grid [rows, cols]; da3 adds pixels [3, H, W].
    #[arg(long)]
    pub out: PathBuf,
    /// DA3 encoder blocks to concatenate (repeat the flag); default the model's last output layer.
    #[arg(long)]
    pub layer: Vec<usize>,
    #[arg(long, default_value_t = 504)]
    pub process_res: u32,
    /// upper_bound_resize, upper_bound_crop, lower_bound_resize or lower_bound_crop.
    #[arg(long, default_value = "upper_bound_resize")]
    pub resize: String,
    /// Depth teacher tile size.
    #[arg(long, default_value_t = 16)]
    pub patch: i64,
    /// cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// DA3 weights dtype: f32, bf16 or f16 (features are saved as f32).
    #[arg(long, default_value = "f32")]
    pub dtype: String,
}

pub fn run(args: &Args) -> Result<()> {
    let device = parse_device(&args.device)?;
    let img = load_image(&args.image)?;
    let start = Instant::now();
    let (features, grid, pixels) = match args.teacher.as_str() {
        "da3" => {
            let ckpt = args
                .checkpoint
                .as_ref()
                .context("--teacher da3 needs --checkpoint DIR")?;
            let mut cfg = Da3TeacherConfig::new(ckpt, img.dimensions());
            cfg.layers = args.layer.clone();
            cfg.kind = parse_dtype(&args.dtype)?;
            cfg.preprocessor = Da3Preprocessor {
                process_res: args.process_res,
                method: args.resize.parse::<ResizeMethod>()?,
                ..Default::default()
            };
            let teacher = Da3Teacher::load(&cfg, device)
                .with_context(|| format!("loading DA3 checkpoint {}", ckpt.display()))?;
            let (w, h) = cfg.preprocessor.output_size(img.width(), img.height())?;
            let features = teacher.features_rgb(&img)?;
            let pixels = cfg.preprocessor.preprocess(&img, Device::Cpu)?;
            let p = i64::from(cfg.preprocessor.patch_size);
            (features, [i64::from(h) / p, i64::from(w) / p], Some(pixels))
        }
        "depth" => {
            let (w, h) = (i64::from(img.width()), i64::from(img.height()));
            let teacher = DepthPatchTeacher::new(h, w, args.patch)?;
            let depth = train::teacher::unpack_depth(&img)?;
            (
                teacher.features(&depth)?,
                [h / args.patch, w / args.patch],
                None,
            )
        }
        other => bail!("unknown teacher `{other}` (da3 or depth)"),
    };
    let elapsed = start.elapsed();
    let grid_t = Tensor::from_slice(&grid);
    let mut tensors: Vec<(&str, &Tensor)> = vec![("features", &features), ("grid", &grid_t)];
    if let Some(p) = &pixels {
        tensors.push(("pixels", p));
    }
    save_safetensors(&args.out, &tensors, None)?;
    println!(
        "{} teacher: features {:?} (grid {}x{}) in {:.1} ms -> {}",
        args.teacher,
        features.size(),
        grid[0],
        grid[1],
        elapsed.as_secs_f64() * 1e3,
        args.out.display()
    );
    Ok(())
}
