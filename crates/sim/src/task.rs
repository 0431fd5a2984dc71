//! Suites mirroring LIBERO's (spatial, object, goal, long): tasks with language
//! instructions, seeded initial states and success predicates on the world state.

use crate::rng::Rng;
use crate::world::{Color, Kind, Object, Size, World};
use crate::SimError;
use serde::{Deserialize, Serialize};

/// Initial states per task.
pub const INIT_STATES: usize = 50;

/// Half-width (metres) of the square region each object's initial position is drawn from,
/// around the task's base layout. LIBERO does the same: its BDDL files give every object a
/// small init region (a few centimetres) on a fixed per-task layout, not the whole table.
pub const INIT_JITTER: f32 = 0.015;

/// Minimum gap between object footprints, and the spatial-reference margin of [`Layout`].
const OBJECT_GAP: f32 = 0.03;
const LAYOUT_MARGIN: f32 = 0.05;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Suite {
    Spatial,
    Object,
    Goal,
    Long,
}

impl Suite {
    pub const ALL: [Suite; 4] = [Suite::Spatial, Suite::Object, Suite::Goal, Suite::Long];

    pub fn name(self) -> &'static str {
        match self {
            Suite::Spatial => "spatial",
            Suite::Object => "object",
            Suite::Goal => "goal",
            Suite::Long => "long",
        }
    }

    /// Step budget per episode, like LIBERO's per-suite max steps.
    pub fn max_steps(self) -> usize {
        match self {
            Suite::Spatial | Suite::Object | Suite::Goal => 160,
            Suite::Long => 360,
        }
    }

    pub fn parse(s: &str) -> Result<Suite, SimError> {
        let t = s.trim().to_ascii_lowercase();
        let t = t.strip_prefix("libero_").unwrap_or(&t);
        Suite::ALL
            .into_iter()
            .find(|x| x.name() == t)
            .ok_or_else(|| SimError::UnknownSuite(s.to_string()))
    }

    /// Suites named by a list like "spatial,long" or "all".
    pub fn parse_list(s: &str) -> Result<Vec<Suite>, SimError> {
        if s.trim().eq_ignore_ascii_case("all") {
            return Ok(Suite::ALL.to_vec());
        }
        s.split(',').map(Suite::parse).collect()
    }

    pub fn tasks(self) -> Vec<Task> {
        match self {
            Suite::Spatial => spatial_tasks(),
            Suite::Object => object_tasks(),
            Suite::Goal => goal_tasks(),
            Suite::Long => long_tasks(),
        }
    }

    pub fn task(self, index: usize) -> Result<Task, SimError> {
        let tasks = self.tasks();
        let count = tasks.len();
        tasks.into_iter().nth(index).ok_or(SimError::TaskIndex {
            suite: self.name().to_string(),
            index,
            count,
        })
    }
}

impl std::fmt::Display for Suite {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Relation {
    On,
    In,
}

/// One sub-task: put object `obj` on / in object `target`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Goal {
    pub obj: usize,
    pub rel: Relation,
    pub target: usize,
}

impl Goal {
    pub fn satisfied(&self, w: &World) -> bool {
        match self.rel {
            Relation::On => w.is_on(self.obj, self.target),
            Relation::In => w.is_in(self.obj, self.target),
        }
    }
}

/// Layout constraints making spatial references unambiguous (target index 0, distractor 1).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Layout {
    Free,
    LeftOf(usize),
    RightOf(usize),
    InFrontOf(usize),
    Behind(usize),
    NearestTo(usize),
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Task {
    pub suite: Suite,
    pub index: usize,
    pub instruction: String,
    /// Short text per sub-task, for the CoT.
    pub subtasks: Vec<String>,
    pub objects: Vec<Object>,
    /// How the CoT names each object.
    pub names: Vec<String>,
    pub goals: Vec<Goal>,
    pub layout: Layout,
}

impl Task {
    /// All sub-tasks hold at once.
    pub fn success(&self, w: &World) -> bool {
        self.goals.iter().all(|g| g.satisfied(w))
    }

    /// The task with only its first sub-task, instructed with the instruction's first clause,
    /// when that clause is an instruction of its own: the text before ", then " or " and put "
    /// ("put the bowl on the plate" of "put the bowl on the plate, then put the yellow block
    /// in the bowl"). None for one-goal tasks and for lists ("put A, B and C in the box").
    pub fn first_subtask_alone(&self) -> Option<Task> {
        if self.goals.len() < 2 {
            return None;
        }
        let clause = [", then ", " and put "]
            .iter()
            .filter_map(|sep| self.instruction.find(sep))
            .min()
            .map(|end| &self.instruction[..end])?;
        Some(Task {
            instruction: clause.to_string(),
            subtasks: self.subtasks[..1].to_vec(),
            goals: self.goals[..1].to_vec(),
            ..self.clone()
        })
    }

    /// Index of the first sub-task not yet satisfied (None when all are).
    pub fn current_subtask(&self, w: &World) -> Option<usize> {
        self.goals.iter().position(|g| !g.satisfied(w))
    }

    /// The seeded initial state `init` (0..INIT_STATES): every object within
    /// [`INIT_JITTER`] of its place in [`Self::base_layout`], the gripper near its home pose.
    pub fn initial_state(&self, init: usize) -> Result<World, SimError> {
        if init >= INIT_STATES {
            return Err(SimError::InitIndex {
                index: init,
                count: INIT_STATES,
            });
        }
        let base = self.base_layout()?;
        let mut rng = Rng::from_parts(&[self.suite as u64, self.index as u64, init as u64]);
        for _ in 0..5000 {
            let mut objs = base.clone();
            for o in objs.iter_mut() {
                o.pos[0] += rng.range(-INIT_JITTER, INIT_JITTER);
                o.pos[1] += rng.range(-INIT_JITTER, INIT_JITTER);
            }
            if !separated(&objs, OBJECT_GAP) || !self.layout_ok(&objs, LAYOUT_MARGIN) {
                continue;
            }
            return Ok(Self::with_gripper(objs, &mut rng));
        }
        Err(SimError::Sampling {
            suite: self.suite.name().to_string(),
            task: self.index,
            init,
        })
    }

    /// Like [`Self::initial_state`] but with the objects placed anywhere on the table (the
    /// task's spatial relation kept) instead of near the fixed base layout: a training-data
    /// randomisation, so that a policy cannot tell where an object is from the instruction
    /// alone. Seeded by `init` and `seed`; evaluation never uses it.
    pub fn random_layout_state(&self, init: usize, seed: u64) -> Result<World, SimError> {
        let mut rng = Rng::from_parts(&[
            self.suite as u64,
            self.index as u64,
            init as u64,
            seed,
            0x1A7,
        ]);
        for _ in 0..20_000 {
            let mut objs = self.objects.clone();
            if place_all(&mut objs, &mut rng, OBJECT_GAP) && self.layout_ok(&objs, LAYOUT_MARGIN) {
                return Ok(Self::with_gripper(objs, &mut rng));
            }
        }
        Err(SimError::Sampling {
            suite: self.suite.name().to_string(),
            task: self.index,
            init,
        })
    }

    /// The world with `objs` and the gripper drawn near its home pose, turned up to 0.2 rad.
    fn with_gripper(objs: Vec<Object>, rng: &mut Rng) -> World {
        let g = [
            rng.range(-0.06, 0.06),
            rng.range(-0.02, 0.08),
            rng.range(0.2, 0.26),
        ];
        let yaw = rng.range(-0.2, 0.2);
        World::new(objs, g, yaw)
    }

    /// The task's fixed object layout that initial states jitter. The goal suite shares one
    /// layout across its tasks (as LIBERO-Goal shares one scene), so only the instruction
    /// tells its tasks apart; every other task has its own.
    pub fn base_layout(&self) -> Result<Vec<Object>, SimError> {
        let key = match self.suite {
            Suite::Goal => 0,
            _ => self.index as u64 + 1,
        };
        let mut rng = Rng::from_parts(&[self.suite as u64, key, 0xBA5E]);
        // Gaps wide enough that no jitter can close them, and spatial references with room
        // for most jitters (initial_state retries the rest).
        for _ in 0..20_000 {
            let mut objs = self.objects.clone();
            if place_all(&mut objs, &mut rng, OBJECT_GAP + 2.0 * INIT_JITTER)
                && self.layout_ok(&objs, LAYOUT_MARGIN + INIT_JITTER)
            {
                return Ok(objs);
            }
        }
        Err(SimError::BaseLayout {
            suite: self.suite.name().to_string(),
            task: self.index,
        })
    }

    fn layout_ok(&self, o: &[Object], m: f32) -> bool {
        let (t, d) = (o[0].pos, o[1].pos);
        match self.layout {
            Layout::Free => true,
            Layout::LeftOf(r) => t[0] < o[r].pos[0] - m && d[0] > o[r].pos[0] + m,
            Layout::RightOf(r) => t[0] > o[r].pos[0] + m && d[0] < o[r].pos[0] - m,
            Layout::InFrontOf(r) => t[1] < o[r].pos[1] - m && d[1] > o[r].pos[1] + m,
            Layout::Behind(r) => t[1] > o[r].pos[1] + m && d[1] < o[r].pos[1] - m,
            Layout::NearestTo(r) => {
                let extra = m - LAYOUT_MARGIN;
                let dist = |p: [f32; 3]| (p[0] - o[r].pos[0]).hypot(p[1] - o[r].pos[1]);
                dist(t) < 0.2 - extra && dist(t) + 0.1 + extra < dist(d)
            }
        }
    }
}

/// No two footprints closer than `gap`.
fn separated(objs: &[Object], gap: f32) -> bool {
    (0..objs.len()).all(|i| (0..i).all(|j| !World::footprints_overlap(&objs[i], &objs[j], gap)))
}

/// Positions on the table at least `gap` apart; fixtures (plates, boxes) first.
fn place_all(objs: &mut [Object], rng: &mut Rng, gap: f32) -> bool {
    for i in 0..objs.len() {
        let mut ok = false;
        for _ in 0..200 {
            let h = objs[i].half;
            let x = rng.range(-0.28 + h, 0.28 - h);
            let y = rng.range(-0.12 + h, 0.26 - h);
            objs[i].pos = [x, y, 0.0];
            if !(0..i).any(|j| World::footprints_overlap(&objs[i], &objs[j], gap)) {
                ok = true;
                break;
            }
        }
        if !ok {
            return false;
        }
    }
    true
}

fn obj(kind: Kind, color: Color, size: Size) -> Object {
    Object::new(kind, color, size)
}

fn make(
    suite: Suite,
    index: usize,
    instruction: &str,
    scene: &[(Object, &str)],
    goals: &[(usize, Relation, usize)],
    layout: Layout,
) -> Task {
    let names: Vec<String> = scene.iter().map(|(_, n)| n.to_string()).collect();
    let goals: Vec<Goal> = goals
        .iter()
        .map(|&(obj, rel, target)| Goal { obj, rel, target })
        .collect();
    let subtasks = goals
        .iter()
        .map(|g| {
            let verb = match (g.rel, scene[g.target].0.kind) {
                (Relation::In, _) => "in",
                (Relation::On, Kind::Block) => "on top of",
                (Relation::On, _) => "on",
            };
            format!("put the {} {} the {}", names[g.obj], verb, names[g.target])
        })
        .collect();
    Task {
        suite,
        index,
        instruction: instruction.to_string(),
        subtasks,
        objects: scene.iter().map(|(o, _)| o.clone()).collect(),
        names,
        goals,
        layout,
    }
}

use Relation::{In, On};

fn spatial_tasks() -> Vec<Task> {
    let scene = [
        (
            obj(Kind::Bowl, Color::Black, Size::Small),
            "target black bowl",
        ),
        (
            obj(Kind::Bowl, Color::Black, Size::Small),
            "other black bowl",
        ),
        (obj(Kind::Plate, Color::White, Size::Small), "plate"),
        (obj(Kind::Box, Color::Brown, Size::Large), "box"),
        (obj(Kind::Block, Color::Red, Size::Small), "red block"),
    ];
    let s = Suite::Spatial;
    let specs: [(&str, usize, Layout); 6] = [
        (
            "pick up the black bowl left of the plate and place it on the plate",
            2,
            Layout::LeftOf(2),
        ),
        (
            "pick up the black bowl right of the plate and place it on the plate",
            2,
            Layout::RightOf(2),
        ),
        (
            "pick up the black bowl in front of the box and place it on the plate",
            2,
            Layout::InFrontOf(3),
        ),
        (
            "pick up the black bowl behind the box and place it on the plate",
            2,
            Layout::Behind(3),
        ),
        (
            "pick up the black bowl next to the red block and place it on the plate",
            2,
            Layout::NearestTo(4),
        ),
        (
            "pick up the black bowl left of the plate and place it in the box",
            3,
            Layout::LeftOf(2),
        ),
    ];
    specs
        .iter()
        .enumerate()
        .map(|(i, (text, target, layout))| {
            let rel = if *target == 3 { In } else { On };
            make(s, i, text, &scene, &[(0, rel, *target)], *layout)
        })
        .collect()
}

fn object_tasks() -> Vec<Task> {
    let scene = [
        (obj(Kind::Box, Color::Brown, Size::Large), "box"),
        (obj(Kind::Block, Color::Red, Size::Small), "red block"),
        (obj(Kind::Block, Color::Green, Size::Small), "green block"),
        (obj(Kind::Block, Color::Blue, Size::Small), "blue block"),
        (obj(Kind::Block, Color::Yellow, Size::Small), "yellow block"),
        (
            obj(Kind::Block, Color::Orange, Size::Small),
            "small orange block",
        ),
        (
            obj(Kind::Block, Color::Orange, Size::Large),
            "large orange block",
        ),
        (obj(Kind::Bowl, Color::Purple, Size::Small), "purple bowl"),
    ];
    let s = Suite::Object;
    let specs = [
        ("pick up the red block and place it in the box", 1),
        ("pick up the green block and place it in the box", 2),
        ("pick up the blue block and place it in the box", 3),
        ("pick up the yellow block and place it in the box", 4),
        ("pick up the small orange block and place it in the box", 5),
        ("pick up the large orange block and place it in the box", 6),
        ("pick up the purple bowl and place it in the box", 7),
    ];
    specs
        .iter()
        .enumerate()
        .map(|(i, (text, o))| make(s, i, text, &scene, &[(*o, In, 0)], Layout::Free))
        .collect()
}

fn goal_tasks() -> Vec<Task> {
    let scene = [
        (obj(Kind::Block, Color::Red, Size::Small), "red block"),
        (obj(Kind::Block, Color::Blue, Size::Small), "blue block"),
        (obj(Kind::Block, Color::Green, Size::Small), "green block"),
        (obj(Kind::Bowl, Color::Black, Size::Large), "bowl"),
        (obj(Kind::Plate, Color::White, Size::Small), "plate"),
        (obj(Kind::Box, Color::Brown, Size::Large), "box"),
    ];
    let s = Suite::Goal;
    let specs: [(&str, (usize, Relation, usize)); 7] = [
        ("put the red block in the bowl", (0, In, 3)),
        ("put the red block on the plate", (0, On, 4)),
        ("stack the red block on the blue block", (0, On, 1)),
        ("put the blue block in the box", (1, In, 5)),
        ("put the bowl on the plate", (3, On, 4)),
        ("stack the blue block on the red block", (1, On, 0)),
        ("put the green block in the bowl", (2, In, 3)),
    ];
    specs
        .iter()
        .enumerate()
        .map(|(i, (text, g))| make(s, i, text, &scene, &[*g], Layout::Free))
        .collect()
}

fn long_tasks() -> Vec<Task> {
    let scene = [
        (obj(Kind::Block, Color::Red, Size::Small), "red block"),
        (obj(Kind::Block, Color::Green, Size::Small), "green block"),
        (obj(Kind::Block, Color::Blue, Size::Small), "blue block"),
        (obj(Kind::Block, Color::Yellow, Size::Small), "yellow block"),
        (obj(Kind::Bowl, Color::Black, Size::Small), "bowl"),
        (obj(Kind::Plate, Color::White, Size::Small), "plate"),
        (obj(Kind::Box, Color::Brown, Size::Large), "box"),
    ];
    let s = Suite::Long;
    type Spec = (&'static str, Vec<(usize, Relation, usize)>);
    let specs: [Spec; 6] = [
        (
            "put the red block in the bowl and put the blue block on the plate",
            vec![(0, In, 4), (2, On, 5)],
        ),
        (
            "stack the blue block on the red block, then stack the green block on the blue block",
            vec![(2, On, 0), (1, On, 2)],
        ),
        (
            "put the red block, the green block and the blue block in the box",
            vec![(0, In, 6), (1, In, 6), (2, In, 6)],
        ),
        (
            "put the bowl on the plate, then put the yellow block in the bowl",
            vec![(4, On, 5), (3, In, 4)],
        ),
        (
            "put the red block on the plate and put the green block in the box",
            vec![(0, On, 5), (1, In, 6)],
        ),
        (
            "put the blue block in the bowl, then put the bowl in the box",
            vec![(2, In, 4), (4, In, 6)],
        ),
    ];
    specs
        .iter()
        .enumerate()
        .map(|(i, (text, g))| make(s, i, text, &scene, g, Layout::Free))
        .collect()
}

/// Find a task (any suite) by its exact instruction (case- and space-insensitive).
pub fn find_task(instruction: &str) -> Option<Task> {
    let norm = |s: &str| {
        s.split_whitespace()
            .collect::<Vec<_>>()
            .join(" ")
            .to_lowercase()
    };
    let want = norm(instruction);
    Suite::ALL
        .into_iter()
        .flat_map(|s| s.tasks())
        .find(|t| norm(&t.instruction) == want)
}
