//! Rendered steps per second at the default resolution: one world step plus both cameras
//! (agent + wrist), RGB + depth (f32 and u16 mm), single thread. Prints the median.

fn main() {
    let renderer = sim::Renderer::default();
    let r = sim::bench::rendered_steps_per_second(renderer, 2000, 7).expect("bench");
    println!(
        "sim render bench: {}x{}, 2 cameras, RGB + depth: median {:.0} steps/s (runs: {:?})",
        r.width,
        r.height,
        r.median_steps_per_s,
        r.runs.iter().map(|v| v.round() as i64).collect::<Vec<_>>()
    );
    let r = sim::bench::rendered_steps_per_second(sim::Renderer::new(128, 128).unwrap(), 500, 5)
        .expect("bench");
    println!(
        "sim render bench: 128x128: median {:.0} steps/s",
        r.median_steps_per_s
    );
}
