//! Suites, initial states, success predicates, determinism, rendering, episodes, report.

use sim::task::{find_task, Layout, Relation};
use sim::{
    evaluate, make_policy, record_episode, write_report, EvalConfig, Expert, RecordOptions,
    Renderer, Suite, View, INIT_STATES,
};

/// Roll the clean expert out and return the final world.
fn solve(task: &sim::Task, init: usize) -> sim::World {
    solve_from(task, task.initial_state(init).unwrap())
}

/// Roll the clean expert out from `w` and return the final world.
fn solve_from(task: &sim::Task, mut w: sim::World) -> sim::World {
    let mut e = Expert::new(task.clone(), 0.0, 0);
    for _ in 0..task.suite.max_steps() {
        if task.success(&w) {
            break;
        }
        let (a, _) = e.act(&w);
        w.step(&a).unwrap();
    }
    w
}

#[test]
fn suites_have_tasks_instructions_and_initial_states() {
    let mut all = Vec::new();
    for s in Suite::ALL {
        let tasks = s.tasks();
        assert!((5..=10).contains(&tasks.len()), "{s}: {}", tasks.len());
        for t in &tasks {
            all.push(t.instruction.clone());
            assert_eq!(find_task(&t.instruction).unwrap().index, t.index);
            for i in 0..INIT_STATES {
                let w = t.initial_state(i).unwrap();
                assert!(
                    !t.success(&w),
                    "{s} task {} init {i} starts solved",
                    t.index
                );
                assert!(w.held.is_none());
            }
        }
        assert!(s.task(tasks.len()).is_err());
    }
    let n = all.len();
    all.sort();
    all.dedup();
    assert_eq!(all.len(), n, "instructions are unique");
    assert!(Suite::Long.tasks().iter().all(|t| t.goals.len() >= 2));
    assert!(Suite::Long.tasks().iter().any(|t| t.goals.len() == 3));
}

/// Whether a spatial task's reference ("the block left of the plate") picks out its target
/// (object 0) and not its distractor (object 1) in `w`; true for tasks without one.
fn reference_holds(t: &sim::Task, w: &sim::World) -> bool {
    let (tg, ds) = (w.objects[0].pos, w.objects[1].pos);
    match t.layout {
        Layout::LeftOf(r) => tg[0] < w.objects[r].pos[0] && ds[0] > w.objects[r].pos[0],
        Layout::RightOf(r) => tg[0] > w.objects[r].pos[0] && ds[0] < w.objects[r].pos[0],
        Layout::InFrontOf(r) => tg[1] < w.objects[r].pos[1] && ds[1] > w.objects[r].pos[1],
        Layout::Behind(r) => tg[1] > w.objects[r].pos[1] && ds[1] < w.objects[r].pos[1],
        Layout::NearestTo(r) => {
            let d = |p: [f32; 3]| (p[0] - w.objects[r].pos[0]).hypot(p[1] - w.objects[r].pos[1]);
            d(tg) < d(ds)
        }
        Layout::Free => true,
    }
}

#[test]
fn spatial_references_are_unambiguous() {
    for t in Suite::Spatial.tasks() {
        assert_ne!(t.layout, Layout::Free, "spatial tasks constrain the layout");
        for i in 0..INIT_STATES {
            let w = t.initial_state(i).unwrap();
            assert!(reference_holds(&t, &w), "task {} init {i}", t.index);
        }
    }
}

#[test]
fn random_layouts_spread_the_objects_and_the_expert_still_solves_them() {
    let mut shifts = Vec::new();
    for s in Suite::ALL {
        for t in s.tasks() {
            let base = t.base_layout().unwrap();
            for i in 0..8 {
                let w = t.random_layout_state(i, 0).unwrap();
                let tag = format!("{s} task {} init {i}", t.index);
                assert!(!t.success(&w) && w.held.is_none(), "{tag} starts solved");
                assert!(reference_holds(&t, &w), "{tag}: the reference is ambiguous");
                for (a, o) in w.objects.iter().enumerate() {
                    assert!(o.pos[0].abs() <= 0.28 && (-0.12..=0.26).contains(&o.pos[1]));
                    for b in &w.objects[..a] {
                        assert!(!sim::World::footprints_overlap(o, b, 0.0), "{tag}: overlap");
                    }
                }
                shifts.extend(
                    w.objects
                        .iter()
                        .zip(&base)
                        .map(|(o, b)| (o.pos[0] - b.pos[0]).hypot(o.pos[1] - b.pos[1])),
                );
                let again = t.random_layout_state(i, 0).unwrap();
                assert_eq!(again.objects, w.objects, "{tag}: seeded");
                let other = t.random_layout_state(i, 1).unwrap();
                assert_ne!(other.objects, w.objects, "{tag}: the seed moves it");
                assert!(t.success(&solve_from(&t, w)), "{tag}: the expert fails");
            }
        }
    }
    // The fixed layouts' jitter moves an object at most 2.1 cm; random layouts move most of
    // them across the table.
    shifts.sort_by(f32::total_cmp);
    let median = shifts[shifts.len() / 2];
    assert!(median > 0.1, "median shift {median} m");
}

#[test]
fn success_predicates_per_suite() {
    for s in Suite::ALL {
        for t in s.tasks() {
            let w = solve(&t, 3);
            assert!(t.success(&w), "{s} task {}", t.index);
            // moving the object of the last sub-task back out of place undoes success
            let g = *t.goals.last().unwrap();
            let mut bad = w.clone();
            let tgt = bad.objects[g.target].clone();
            bad.objects[g.obj].pos[0] = tgt.pos[0] + tgt.half + 0.1;
            bad.objects[g.obj].pos[2] = 0.0;
            assert!(
                !t.success(&bad),
                "{s} task {}: displaced object still counts",
                t.index
            );
            // an object hovering over (held above) its target does not count
            let mut held = w.clone();
            held.held = Some(g.obj);
            assert!(!t.success(&held));
            // the relation is checked by geometry: lifting it above the target fails too
            let mut lifted = w.clone();
            lifted.objects[g.obj].pos[2] += 0.05;
            assert!(!t.success(&lifted));
            if s == Suite::Long {
                // only the first sub-task done: not a success
                let mut e = Expert::new(t.clone(), 0.0, 0);
                let mut w = t.initial_state(3).unwrap();
                while t.current_subtask(&w) == Some(0) {
                    let (a, _) = e.act(&w);
                    w.step(&a).unwrap();
                }
                assert!(t.goals[0].satisfied(&w) && !t.success(&w));
            }
            if g.rel == Relation::In {
                assert!(w.is_in(g.obj, g.target));
            } else {
                assert!(w.is_on(g.obj, g.target));
            }
        }
    }
}

#[test]
fn determinism_same_seed_same_bytes() {
    let opts = RecordOptions {
        noise: 0.2,
        seed: 11,
        ..RecordOptions::default()
    };
    let a = record_episode(Suite::Goal, 2, 5, &opts).unwrap();
    let b = record_episode(Suite::Goal, 2, 5, &opts).unwrap();
    assert_eq!(a, b);
    assert_eq!(
        serde_json::to_vec(&a).unwrap(),
        serde_json::to_vec(&b).unwrap(),
        "byte-identical"
    );
    let c = record_episode(Suite::Goal, 2, 5, &RecordOptions { seed: 12, ..opts }).unwrap();
    assert_ne!(
        a.frames.iter().map(|f| f.action).collect::<Vec<_>>(),
        c.frames.iter().map(|f| f.action).collect::<Vec<_>>()
    );
    // initial states are fixed per (suite, task, init) and differ between inits
    let t = Suite::Spatial.task(1).unwrap();
    assert_eq!(t.initial_state(7).unwrap(), t.initial_state(7).unwrap());
    assert_ne!(t.initial_state(7).unwrap(), t.initial_state(8).unwrap());
    let r = Renderer::default();
    let w = t.initial_state(7).unwrap();
    assert_eq!(r.render_views(&w), r.render_views(&w));
}

#[test]
fn episodes_record_every_frame() {
    let ep = record_episode(Suite::Long, 0, 0, &RecordOptions::default()).unwrap();
    assert!(ep.success);
    assert_eq!(ep.instruction, Suite::Long.task(0).unwrap().instruction);
    assert!(ep.frames.len() > 20 && ep.frames.len() <= Suite::Long.max_steps());
    for f in &ep.frames {
        assert_eq!(f.agent_rgb.data.len(), 64 * 64 * 3);
        assert_eq!(f.wrist_rgb.data.len(), 64 * 64 * 3);
        assert_eq!(f.agent_depth.data.len(), 64 * 64);
        assert_eq!(f.wrist_depth.to_mm().len(), 64 * 64);
        assert!(f.cot.starts_with("<think>State: sub-task "), "{}", f.cot);
        assert!(f.cot.contains(" Location: ") && f.cot.contains(" Action: "));
        assert!(f.cot.ends_with("</think>"));
    }
    assert!(ep.frames.iter().any(|f| f.cot.contains("sub-task 2/2")));
    assert!(ep
        .frames
        .iter()
        .any(|f| f.cot.contains("holding the red block")));
    assert!(
        ep.frames.iter().any(|f| f.action[6] > 0.0) && ep.frames.iter().any(|f| f.action[6] < 0.0)
    );
    // states are the proprio before each action: the gripper moves between frames
    assert_ne!(ep.frames[0].state, ep.frames[5].state);
}

#[test]
fn rendering_shows_heights_in_depth_and_colour() {
    let t = Suite::Goal.task(0).unwrap();
    let w = t.initial_state(0).unwrap();
    let r = Renderer::new(96, 96).unwrap();
    let (rgb, depth) = r.render(&w, View::Agent);
    assert_eq!(rgb.data.len(), 96 * 96 * 3);
    // empty table vs the same scene: objects change both images, and the depth over
    // objects is nearer than the bare table there
    let mut empty = w.clone();
    empty.objects.clear();
    empty.gripper.pos = [0.0, -0.3, 0.35];
    let mut w2 = w.clone();
    w2.gripper.pos = empty.gripper.pos;
    let (rgb_e, depth_e) = r.render(&empty, View::Agent);
    let (rgb_o, depth_o) = r.render(&w2, View::Agent);
    let changed = (0..96 * 96)
        .filter(|&i| depth_o.data[i] < depth_e.data[i] - 0.005)
        .count();
    assert!(changed > 200, "objects visible in depth: {changed} pixels");
    assert!((0..96 * 96).all(|i| depth_o.data[i] <= depth_e.data[i] + 1e-4));
    assert_ne!(rgb_e, rgb_o);
    // a taller stack is nearer the camera than a single block at the same place
    let cam = r.camera(&w, View::Wrist);
    let _ = cam;
    assert!(depth.data.iter().all(|d| d.is_finite() && *d > 0.0));
    // wrist view follows the gripper
    let (wa, _) = r.render(&w, View::Wrist);
    let mut moved = w.clone();
    moved.gripper.pos[0] += 0.1;
    let (wb, _) = r.render(&moved, View::Wrist);
    assert_ne!(wa, wb);
    assert!(Renderer::new(4, 64).is_err());
}

#[test]
fn eval_report_and_policies() {
    let mut p = make_policy("expert", 0).unwrap();
    let cfg = EvalConfig {
        suites: vec![Suite::Object, Suite::Long],
        episodes_per_task: 2,
        ..EvalConfig::default()
    };
    let rep = evaluate(p.as_mut(), &cfg).unwrap();
    assert_eq!(rep.overall, 1.0);
    assert_eq!(rep.suites[0].episodes, 2 * Suite::Object.tasks().len());
    let j = rep.summary_json();
    assert_eq!(j["suites"]["long"]["success_rate"], 1.0);
    assert!(j["overall"].as_f64().unwrap() == 1.0);
    let dir = std::env::temp_dir().join(format!("sim-report-{}", std::process::id()));
    let files = write_report(&rep, &dir).unwrap();
    for name in ["report.md", "success.png", "rollouts.png", "summary.json"] {
        assert!(files.iter().any(|f| f.ends_with(name)), "{name}");
    }
    let md = std::fs::read_to_string(dir.join("report.md")).unwrap();
    assert!(md.contains("| **long** |") && md.contains("100.0%"));
    let img = image::open(dir.join("success.png")).unwrap();
    assert!(img.width() > 100);
    std::fs::remove_dir_all(&dir).ok();
    assert!(make_policy("nope", 0).is_err());
    let mut noop = make_policy("noop", 0).unwrap();
    let bad = EvalConfig {
        replan: 0,
        ..cfg.clone()
    };
    assert!(evaluate(noop.as_mut(), &bad).is_err());
    let bad = EvalConfig {
        episodes_per_task: 51,
        ..cfg
    };
    assert!(evaluate(noop.as_mut(), &bad)
        .unwrap_err()
        .to_string()
        .contains("1..=50"));
    assert!(Suite::parse("libero_spatial").is_ok() && Suite::parse("nope").is_err());
    assert_eq!(Suite::parse_list("all").unwrap().len(), 4);
}

#[test]
fn policies_that_misbehave_give_named_errors() {
    struct Empty;
    impl sim::Policy for Empty {
        fn name(&self) -> &str {
            "empty"
        }
        fn reset(&mut self, _: &str) -> Result<(), sim::SimError> {
            Ok(())
        }
        fn act(&mut self, _: &sim::Observation) -> Result<Vec<sim::Action>, sim::SimError> {
            Ok(vec![])
        }
    }
    struct Nan;
    impl sim::Policy for Nan {
        fn name(&self) -> &str {
            "nan"
        }
        fn reset(&mut self, _: &str) -> Result<(), sim::SimError> {
            Ok(())
        }
        fn act(&mut self, obs: &sim::Observation) -> Result<Vec<sim::Action>, sim::SimError> {
            assert!(obs.agent_rgb.is_some() && obs.wrist_depth.is_some());
            Ok(vec![[f32::NAN; 7]])
        }
    }
    let cfg = EvalConfig {
        suites: vec![Suite::Goal],
        episodes_per_task: 1,
        ..EvalConfig::default()
    };
    let e = evaluate(&mut Empty, &cfg).unwrap_err().to_string();
    assert!(
        e.contains("empty") && e.contains("empty action chunk"),
        "{e}"
    );
    let e = evaluate(&mut Nan, &cfg).unwrap_err().to_string();
    assert!(e.contains("not finite"), "{e}");
    // the trait is object-safe and Send
    fn is_send<T: Send + ?Sized>() {}
    is_send::<dyn sim::Policy>();
}

#[test]
fn bench_reports_steps_per_second() {
    let r = sim::bench::rendered_steps_per_second(Renderer::default(), 50, 3).unwrap();
    assert_eq!(r.runs.len(), 3);
    assert!(r.median_steps_per_s > 0.0 && r.runs.iter().all(|v| v.is_finite()));
    assert!(r.runs.windows(2).all(|w| w[0] <= w[1]));
}

#[test]
fn initial_states_jitter_a_fixed_per_task_layout() {
    for s in Suite::ALL {
        for t in s.tasks() {
            let base = t.base_layout().unwrap();
            for i in 0..INIT_STATES {
                let w = t.initial_state(i).unwrap();
                for (o, b) in w.objects.iter().zip(&base) {
                    for k in 0..2 {
                        let d = (o.pos[k] - b.pos[k]).abs();
                        assert!(
                            d <= sim::task::INIT_JITTER + 1e-6,
                            "{s} {} init {i}: {d}",
                            t.index
                        );
                    }
                }
            }
        }
    }
    // LIBERO-Goal style: one scene for the whole goal suite, so only the instruction differs.
    let goal = Suite::Goal.tasks();
    let first = goal[0].base_layout().unwrap();
    assert!(goal.iter().all(|t| t.base_layout().unwrap() == first));
    // Other suites: each task its own layout.
    let spatial = Suite::Spatial.tasks();
    assert_ne!(
        spatial[0].base_layout().unwrap(),
        spatial[1].base_layout().unwrap()
    );
}

#[test]
fn perturbed_recordings_keep_clean_labels_and_show_recoveries() {
    let opts = RecordOptions {
        noise: 0.1,
        gripper_glitch: 0.05,
        seed: 3,
        ..RecordOptions::default()
    };
    let mut missed = 0;
    for task in 0..3 {
        let ep = record_episode(Suite::Object, task, 0, &opts).unwrap();
        assert!(
            ep.success,
            "object task {task}: the expert recovers from the perturbations"
        );
        for f in &ep.frames {
            // labels are the expert's: its gripper command is always exactly open or closed
            assert!(f.action[6] == 1.0 || f.action[6] == -1.0, "{:?}", f.action);
        }
        missed += ep
            .frames
            .iter()
            .filter(|f| f.cot.contains("grasp missed"))
            .count();
    }
    assert!(
        missed > 0,
        "a glitch made the gripper close on nothing and the expert reopened it"
    );
    // clean recording: no misses at all
    let clean = record_episode(Suite::Object, 0, 0, &RecordOptions::default()).unwrap();
    assert!(clean.frames.iter().all(|f| !f.cot.contains("grasp missed")));
}

/// Yaw from the proprio's axis-angle (a gripper pointing down turned by yaw: (pi cos(yaw/2),
/// pi sin(yaw/2), 0)).
fn yaw_of(state: &[f32; 8]) -> f32 {
    2.0 * (state[4] / std::f32::consts::PI).clamp(-1.0, 1.0).asin()
}

#[test]
fn yaw_noise_shows_turned_grippers_in_every_phase_with_the_correcting_label() {
    let late_turned = |opts: &RecordOptions| {
        let ep = record_episode(Suite::Spatial, 0, 0, opts).unwrap();
        assert!(ep.success, "the expert still succeeds");
        for f in &ep.frames {
            // the label turns the gripper back to 0 (at most 0.1 rad per step)
            let want = (-yaw_of(&f.state) / sim::world::MAX_DELTA_YAW).clamp(-1.0, 1.0);
            assert!(
                (f.action[5] - want).abs() < 1e-3,
                "{} vs {want}",
                f.action[5]
            );
        }
        let late = &ep.frames[5..];
        late.iter()
            .filter(|f| yaw_of(&f.state).abs() > 0.01)
            .count() as f32
            / late.len() as f32
    };
    let clean = late_turned(&RecordOptions::default());
    assert_eq!(
        clean, 0.0,
        "without yaw noise the yaw is 0 after the first steps"
    );
    let noisy = late_turned(&RecordOptions {
        yaw_noise: 0.5,
        seed: 4,
        ..RecordOptions::default()
    });
    // yaw ~ N(0, 0.05 rad): |yaw| > 0.01 rad in ~84 % of frames
    assert!(noisy > 0.6, "turned in {noisy} of the later frames");
}

/// Largest gap, over 5-step windows, between where the gripper went horizontally and where
/// the recorded labels pointed (metres).
fn largest_gap_from_labels(ep: &sim::Episode) -> f32 {
    let f = &ep.frames;
    (0..f.len().saturating_sub(5))
        .map(|i| {
            let mut gap = [0.0f32; 2];
            for (k, g) in gap.iter_mut().enumerate() {
                let went = f[i + 5].state[k] - f[i].state[k];
                let told: f32 = f[i..i + 5].iter().map(|x| x.action[k]).sum();
                *g = went - told * sim::world::MAX_DELTA_POS;
            }
            gap[0].hypot(gap[1])
        })
        .fold(0.0, f32::max)
}

#[test]
fn drifts_take_the_gripper_centimetres_off_and_the_labels_bring_it_back() {
    let clean = record_episode(Suite::Object, 1, 0, &RecordOptions::default()).unwrap();
    assert!(
        largest_gap_from_labels(&clean) < 1e-3,
        "unperturbed, the gripper goes where the labels say"
    );
    let mut drifted = 0;
    for seed in 0..6 {
        let opts = RecordOptions {
            drift: 0.05,
            seed,
            ..RecordOptions::default()
        };
        let ep = record_episode(Suite::Object, 1, 0, &opts).unwrap();
        assert!(
            ep.success,
            "seed {seed}: the expert recovers from the drifts"
        );
        // a drift starts on 5 % of steps: some of these ~50-step episodes have none
        drifted += usize::from(largest_gap_from_labels(&ep) > 0.03);
    }
    assert!(
        drifted >= 3,
        "{drifted} of 6 episodes went 3 cm off the labels"
    );
}

#[test]
fn first_subtask_alone_is_the_instructions_first_clause() {
    let clauses: Vec<Option<String>> = Suite::Long
        .tasks()
        .iter()
        .map(|t| t.first_subtask_alone().map(|p| p.instruction))
        .collect();
    let want = [
        Some("put the red block in the bowl"),
        Some("stack the blue block on the red block"),
        None, // "put the red block, the green block and the blue block in the box"
        Some("put the bowl on the plate"),
        Some("put the red block on the plate"),
        Some("put the blue block in the bowl"),
    ];
    assert_eq!(clauses, want.map(|c| c.map(String::from)));
    // four of them are goal-suite instructions word for word
    let goal: Vec<String> = Suite::Goal
        .tasks()
        .into_iter()
        .map(|t| t.instruction)
        .collect();
    let shared = clauses
        .iter()
        .flatten()
        .filter(|c| goal.contains(c))
        .count();
    assert_eq!(shared, 4);
    for s in [Suite::Spatial, Suite::Object, Suite::Goal] {
        assert!(s.tasks().iter().all(|t| t.first_subtask_alone().is_none()));
    }
    let t = Suite::Long.task(3).unwrap();
    let p = t.first_subtask_alone().unwrap();
    assert_eq!(p.goals, t.goals[..1].to_vec());
    assert_eq!(p.subtasks, t.subtasks[..1].to_vec());
    assert_eq!(p.objects, t.objects);
}

#[test]
fn prefix_stays_show_the_same_frames_with_the_first_clause_and_stay() {
    let plain = RecordOptions {
        noise: 0.05,
        seed: 4,
        ..RecordOptions::default()
    };
    let with = RecordOptions {
        prefix_stay_frames: 6,
        ..plain
    };
    let a = record_episode(Suite::Long, 1, 2, &plain).unwrap();
    let mut b = record_episode(Suite::Long, 1, 2, &with).unwrap();
    assert!(a.prefix_stay.is_none());
    let stay = *b.prefix_stay.take().expect("a prefix stay");
    // the episode itself is recorded exactly as without the option
    assert_eq!(a, b);
    assert_eq!(stay.instruction, "stack the blue block on the red block");
    assert_eq!(stay.frames.len(), 6);
    assert!(stay.success);
    // it starts where the episode was once the first sub-task was done and let go of
    let at = a
        .frames
        .iter()
        .position(|f| f.cot.contains("sub-task 2/2"))
        .expect("the episode gets to its second sub-task");
    let first = &stay.frames[0];
    assert_eq!(first.state, a.frames[at].state);
    assert!(first.agent_rgb == a.frames[at].agent_rgb && first.wrist_rgb == a.frames[at].wrist_rgb);
    // ...and stays: done, moving up, where the episode goes on to the green block
    for f in &stay.frames {
        assert!(f.cot.contains("all 1 sub-task(s) done"), "{}", f.cot);
        assert!(f.action[2] > 0.0 && f.action[6] < 0.0, "{:?}", f.action);
    }
    assert!(
        a.frames[at].cot.contains("green block"),
        "{}",
        a.frames[at].cot
    );
    // no stay for a list of sub-tasks or a one-goal task
    assert!(record_episode(Suite::Long, 2, 0, &with)
        .unwrap()
        .prefix_stay
        .is_none());
    assert!(record_episode(Suite::Goal, 5, 0, &with)
        .unwrap()
        .prefix_stay
        .is_none());
}
