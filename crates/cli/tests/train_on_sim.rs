//! The training path end to end on real files: demonstrations recorded by `dualcot sim record`
//! (a LeRobot v3.0 dataset), the transformers-made tiny Qwen3-VL checkpoint directory and the
//! tiny Qwen3 aux LM; samples → normalised batches (depth teacher from the recorded depth
//! camera) → DualCoT loss → AdamW steps. The loss must fall.

mod common;

use data::dataset::LeRobotDataset;
use data::loader::{for_each_batch, LoaderConfig};
use data::normalize::{FeatureStats, NormMode, Normalizer};
use data::sample::{SampleReader, SampleSchema};
use models::processor::ImageProcessor;
use models::prompt::Tokenizer;
use models::qwen3_vl::Qwen3VlConfig;
use policy::action_head::DitConfig;
use policy::linguistic_cot::AuxDecoder;
use policy::sequence::PromptTokens;
use policy::visual_cot::{DepthPatchTeacher, Teacher};
use policy::{DualCotPolicy, PolicyConfig};
use std::path::PathBuf;
use tch::{Device, Kind};
use train::batch::BatchBuilder;
use train::optim::{AdamW, AdamWConfig};
use train::params::policy_parameters;
use train::schedule::Schedule;
use train::step::{train_step, StepConfig, StepModels};
use train::teacher::TeacherInput;

fn fixtures() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../fixtures"))
}

/// Training seeds libtorch's global RNG: tests of this binary that train take turns.
static RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn trains_on_a_recorded_dataset_with_a_tiny_hf_checkpoint() {
    let _rng = RNG.lock().unwrap_or_else(|e| e.into_inner());
    let root = common::tmp("train-on-sim");
    common::record_goal_demos(&root);
    let ds = LeRobotDataset::open(&root).unwrap();
    let horizon = 4;
    let schema = SampleSchema {
        cameras: vec![
            "observation.images.image".into(),
            "observation.images.wrist_image".into(),
            "observation.images.depth".into(),
        ],
        horizon,
        cot: data::cot::CotSource::Text {
            column: "cot".into(),
        },
        ..Default::default()
    };
    let reader = SampleReader::new(&ds, schema).unwrap();

    let ckpt = fixtures().join("qwen3vl_tiny");
    let tok = Tokenizer::from_file(&ckpt.join("tokenizer.json")).unwrap();
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("meta/stats.json")).unwrap())
            .unwrap();
    let action_norm = Normalizer::new(
        NormMode::MinMax,
        FeatureStats::from_lerobot(&stats, "action").unwrap(),
        &[6],
    )
    .unwrap();
    let state_norm = Normalizer::new(
        NormMode::MeanStd,
        FeatureStats::from_lerobot(&stats, "observation.state").unwrap(),
        &[],
    )
    .unwrap();
    let teacher = DepthPatchTeacher::new(64, 64, 16).unwrap();
    let builder = BatchBuilder {
        processor: ImageProcessor::from_file(ckpt.join("preprocessor_config.json")).unwrap(),
        tokenizer: Tokenizer::from_file(&ckpt.join("tokenizer.json")).unwrap(),
        aux_tokenizer: Tokenizer::from_file(&fixtures().join("qwen3_tiny/tokenizer.json")).unwrap(),
        cot_end: Some(502),
        max_cot_tokens: 48,
        vlm_cameras: 2,
        transform: Default::default(),
        state: Some(state_norm),
        action: action_norm,
        teacher: TeacherInput::PackedDepth {
            camera: 2,
            teacher: DepthPatchTeacher::new(64, 64, 16).unwrap(),
        },
        horizon,
        device: Device::Cpu,
    };

    let vlm_cfg = Qwen3VlConfig::from_file(&ckpt.join("config.json")).unwrap();
    let mut cfg = PolicyConfig::libero(DitConfig::preset("tiny").unwrap(), teacher.dims(), 64);
    cfg.visual_cot_heads = 4;
    cfg.horizon = horizon as i64;
    tch::manual_seed(0);
    let policy = DualCotPolicy::new(
        &vlm_cfg,
        PromptTokens::from_tokenizer(&tok).unwrap(),
        cfg,
        Device::Cpu,
    )
    .unwrap();
    policy.load_vlm(&ckpt).unwrap();
    let aux = AuxDecoder::from_pretrained(&fixtures().join("qwen3_tiny"), Device::Cpu, Kind::Float)
        .unwrap();
    let mut opt = AdamW::new(policy_parameters(&policy), AdamWConfig::uniform(2e-3, 3)).unwrap();
    let schedule = Schedule {
        warmup_steps: 5,
        total_steps: 200,
        floor: 0.1,
    };
    let step_cfg = StepConfig {
        seed: 0,
        max_grad_norm: Some(1.0),
    };

    // one fixed batch first (must overfit), then a short pass of the shuffled loader
    let fixed = reader.samples(&[0, 40, 80, 120]).unwrap();
    let (obs, targets) = builder.build(&fixed).unwrap();
    assert_eq!(
        targets.teacher_features.as_ref().unwrap().size(),
        [4, 16, 256]
    );
    assert!(
        targets.cot_mask.sum(Kind::Int64).int64_value(&[]) > 0,
        "recorded CoT reaches the batch"
    );
    let models = StepModels {
        policy: &policy,
        aux: Some(&aux),
        replicas: None,
        ranks: None,
    };
    let mut losses = Vec::new();
    for step in 0..100 {
        let r = train_step(
            &models,
            &mut opt,
            &schedule,
            &step_cfg,
            step,
            &[(&obs[..], &targets)],
        )
        .unwrap();
        assert!(!r.skipped);
        if step % 25 == 0 || step == 99 {
            println!(
                "step {step}: total {:.3}, action {:.3}, visual {:.4}, linguistic {:.3}",
                r.loss,
                r.action,
                r.visual.unwrap(),
                r.linguistic.unwrap()
            );
        }
        losses.push(r.loss);
    }
    let first = losses[..3].iter().sum::<f64>() / 3.0;
    let last = losses[losses.len() - 3..].iter().sum::<f64>() / 3.0;
    println!("fixed batch: loss {first:.3} -> {last:.3} over 100 steps");
    assert!(last < 0.5 * first, "loss fell only from {first} to {last}");

    let loader = LoaderConfig {
        batch_size: 4,
        workers: 2,
        seed: 1,
        ..Default::default()
    };
    let mut step = 100;
    for_each_batch(&reader, &loader, 0, |i, samples| {
        if i >= 5 {
            return Ok(());
        }
        let (obs, targets) = builder
            .build(&samples)
            .map_err(|e| data::DataError::input(e.to_string()))?;
        let r = train_step(
            &models,
            &mut opt,
            &schedule,
            &step_cfg,
            step,
            &[(&obs[..], &targets)],
        )
        .map_err(|e| data::DataError::input(e.to_string()))?;
        assert!(r.loss.is_finite());
        step += 1;
        Ok(())
    })
    .unwrap();
}

/// `dualcot train`'s loop with the teacher cache on and off: the same losses step for step (the
/// cached features are the live ones, bit for bit), plots next to the checkpoints, and a second
/// run on the same cache directory reuses the cache.
#[test]
fn teacher_cache_on_and_off_give_the_same_losses() {
    let _rng = RNG.lock().unwrap_or_else(|e| e.into_inner());
    let root = common::tmp("train-cache-demos");
    common::record_goal_demos(&root);
    let cache_dir = common::tmp("train-cache-dir");
    let run = |name: &str, cached: bool, steps: u64| {
        let out = common::tmp(name);
        let sets: Vec<String> = vec![
            format!("model.vlm={}", fixtures().join("qwen3vl_tiny").display()),
            "model.cot=visual".into(),
            "model.repeated_diffusion_steps=1".into(),
            format!("data.dataset={}", root.display()),
            format!("data.teacher_cache={cached}"),
            format!("data.teacher_cache_dir={}", cache_dir.display()),
            format!("output.dir={}", out.display()),
            format!("optim.steps={steps}"),
            "optim.batch_size=2".into(),
            "output.log_every=1".into(),
            "output.checkpoint_every=2".into(),
        ];
        let cfg =
            train::config::TrainConfig::load(&common::repo().join("configs/sim_tiny.toml"), &sets)
                .unwrap();
        let summary = train::run::run(&cfg, train::run::Start::New, Device::Cpu, false).unwrap();
        let terms: Vec<(f64, f64)> =
            train::metrics::MetricsLog::read(&out.join(train::run::METRICS_FILE))
                .unwrap()
                .iter()
                .map(|r| (r["loss"].as_f64().unwrap(), r["visual"].as_f64().unwrap()))
                .collect();
        for plot in [train::plots::LOSS_PLOT, train::plots::LR_PLOT] {
            assert!(out.join(plot).is_file(), "{name}: {plot}");
        }
        (summary, terms)
    };
    let (off, live) = run("train-cache-off", false, 4);
    let (on, cached) = run("train-cache-on", true, 4);
    println!("cache off {live:?}\ncache on  {cached:?}");
    assert_eq!(live.len(), 4);
    assert_eq!(
        live, cached,
        "the loss sequence must not depend on the cache"
    );
    assert!(off.teacher_cache.is_none());
    let status = on.teacher_cache.unwrap();
    assert_eq!(status.built.as_deref(), Some("no cache yet"));
    assert_eq!(status.frames, LeRobotDataset::open(&root).unwrap().len());
    let (again, _) = run("train-cache-again", true, 1);
    assert_eq!(again.teacher_cache.unwrap().built, None, "reused");
}
