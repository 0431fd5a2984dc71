//! Throughput of the simulator: steps per second with both cameras rendered (RGB + depth).

use crate::render::Renderer;
use crate::rng::Rng;
use crate::task::Suite;
use crate::SimError;
use std::time::Instant;

#[derive(Clone, Debug, serde::Serialize)]
pub struct BenchResult {
    pub width: u32,
    pub height: u32,
    pub steps_per_run: usize,
    /// Steps per second of each run (step + render both cameras), sorted.
    pub runs: Vec<f64>,
    /// The median run ([`numeric::quantile`]: the mean of the middle two for an even count).
    pub median_steps_per_s: f64,
}

/// Time `runs` runs of `steps` random-action steps on a `long` scene, each step rendering
/// both cameras (RGB + depth) and converting depth to millimetres; single thread.
pub fn rendered_steps_per_second(
    renderer: Renderer,
    steps: usize,
    runs: usize,
) -> Result<BenchResult, SimError> {
    let task = Suite::Long.task(0)?;
    let mut rng = Rng::new(7);
    let mut rates = Vec::with_capacity(runs.max(1));
    let mut sink = 0u64;
    for r in 0..runs.max(1) {
        let mut world = task.initial_state(r % crate::INIT_STATES)?;
        let t0 = Instant::now();
        for _ in 0..steps.max(1) {
            let mut a = [0.0f32; 7];
            for v in a.iter_mut() {
                *v = rng.range(-1.0, 1.0);
            }
            world.step(&a)?;
            let v = renderer.render_views(&world);
            sink = sink.wrapping_add(v.agent_rgb.data[0] as u64 + v.wrist_depth.to_mm()[0] as u64);
        }
        rates.push(steps.max(1) as f64 / t0.elapsed().as_secs_f64());
    }
    std::hint::black_box(sink);
    rates.sort_by(|a, b| a.total_cmp(b));
    let median = numeric::quantile::quantile_sorted(&rates, 0.5);
    Ok(BenchResult {
        width: renderer.width,
        height: renderer.height,
        steps_per_run: steps.max(1),
        runs: rates,
        median_steps_per_s: median,
    })
}
