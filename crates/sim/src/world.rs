//! The tabletop world: objects with support relations, a kinematic gripper, and the motion
//! rules (grasp, release onto / into, no interpenetration, bounded deltas).

use crate::SimError;
use serde::{Deserialize, Serialize};

/// Gripper workspace (fingertip centre), metres. x right, y away from the agent camera, z up.
pub const WORKSPACE_MIN: [f32; 3] = [-0.40, -0.35, 0.0];
pub const WORKSPACE_MAX: [f32; 3] = [0.40, 0.35, 0.35];
/// Table top extent (z = 0).
pub const TABLE_HALF: [f32; 2] = [0.5, 0.42];
/// Translation per step at |action| = 1, metres.
pub const MAX_DELTA_POS: f32 = 0.015;
/// Yaw change per step at |action| = 1, radians.
pub const MAX_DELTA_YAW: f32 = 0.1;
/// Finger opening when open, metres.
pub const GRIPPER_OPEN_WIDTH: f32 = 0.08;
/// Wall / floor thickness of containers.
pub const WALL: f32 = 0.008;
/// Half-size of the fingertip body used for collisions.
pub const TIP_HALF: f32 = 0.008;
/// Height of the finger body above the tip.
pub const FINGER_LEN: f32 = 0.045;
const EPS: f32 = 1e-4;

/// A 7-D action like LIBERO's: Δxyz, Δrotation (only yaw, index 5, is used), gripper
/// (−1 open, +1 close, 0 keep). Components are clamped to [−1, 1].
pub type Action = [f32; 7];

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    Block,
    Bowl,
    Plate,
    Box,
}

impl Kind {
    pub fn name(self) -> &'static str {
        match self {
            Kind::Block => "block",
            Kind::Bowl => "bowl",
            Kind::Plate => "plate",
            Kind::Box => "box",
        }
    }
    pub fn graspable(self) -> bool {
        matches!(self, Kind::Block | Kind::Bowl)
    }
    pub fn is_container(self) -> bool {
        matches!(self, Kind::Bowl | Kind::Box)
    }
    /// Square footprint (blocks, boxes) or round (bowls, plates).
    pub fn is_round(self) -> bool {
        matches!(self, Kind::Bowl | Kind::Plate)
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Color {
    Red,
    Green,
    Blue,
    Yellow,
    Purple,
    Orange,
    White,
    Black,
    Brown,
}

impl Color {
    pub fn name(self) -> &'static str {
        match self {
            Color::Red => "red",
            Color::Green => "green",
            Color::Blue => "blue",
            Color::Yellow => "yellow",
            Color::Purple => "purple",
            Color::Orange => "orange",
            Color::White => "white",
            Color::Black => "black",
            Color::Brown => "brown",
        }
    }
    pub fn rgb(self) -> [f32; 3] {
        match self {
            Color::Red => [0.86, 0.16, 0.14],
            Color::Green => [0.20, 0.70, 0.25],
            Color::Blue => [0.18, 0.34, 0.88],
            Color::Yellow => [0.96, 0.85, 0.18],
            Color::Purple => [0.60, 0.28, 0.76],
            Color::Orange => [0.97, 0.52, 0.10],
            Color::White => [0.95, 0.95, 0.93],
            Color::Black => [0.17, 0.17, 0.19],
            Color::Brown => [0.55, 0.36, 0.20],
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Size {
    Small,
    Large,
}

/// What an object rests on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Support {
    Table,
    /// Resting on the top surface of object `i` (stacked / placed on).
    On(usize),
    /// Resting on the inner floor of container `i`.
    In(usize),
    /// Held by the gripper.
    Held,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Object {
    pub kind: Kind,
    pub color: Color,
    pub size: Size,
    /// Centre x, y and bottom z, metres.
    pub pos: [f32; 3],
    /// Half-width (square footprint) or radius (round footprint).
    pub half: f32,
    pub height: f32,
    pub support: Support,
}

impl Object {
    pub fn new(kind: Kind, color: Color, size: Size) -> Self {
        let large = size == Size::Large;
        let (half, height) = match (kind, large) {
            (Kind::Block, false) => (0.02, 0.04),
            (Kind::Block, true) => (0.028, 0.056),
            (Kind::Bowl, false) => (0.045, 0.04),
            (Kind::Bowl, true) => (0.055, 0.045),
            (Kind::Plate, false) => (0.07, 0.012),
            (Kind::Plate, true) => (0.085, 0.012),
            (Kind::Box, false) => (0.075, 0.06),
            (Kind::Box, true) => (0.09, 0.07),
        };
        Self {
            kind,
            color,
            size,
            pos: [0.0; 3],
            half,
            height,
            support: Support::Table,
        }
    }
    pub fn top(&self) -> f32 {
        self.pos[2] + self.height
    }
    /// "the small red block", "the black bowl".
    pub fn name(&self, with_size: bool) -> String {
        if with_size {
            let s = match self.size {
                Size::Small => "small",
                Size::Large => "large",
            };
            format!("{} {} {}", s, self.color.name(), self.kind.name())
        } else {
            format!("{} {}", self.color.name(), self.kind.name())
        }
    }
    pub fn inner_half(&self) -> f32 {
        self.half - WALL
    }
    pub fn inner_floor(&self) -> f32 {
        self.pos[2] + WALL
    }
    fn fp(&self) -> Footprint {
        Footprint {
            x: self.pos[0],
            y: self.pos[1],
            half: self.half,
            round: self.kind.is_round(),
        }
    }
    fn inner_fp(&self) -> Footprint {
        Footprint {
            half: self.inner_half(),
            ..self.fp()
        }
    }
}

/// A 2-D footprint: an axis-aligned square or a disc.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Footprint {
    pub x: f32,
    pub y: f32,
    pub half: f32,
    pub round: bool,
}

impl Footprint {
    pub fn contains_point(&self, x: f32, y: f32) -> bool {
        let (dx, dy) = (x - self.x, y - self.y);
        if self.round {
            dx * dx + dy * dy <= self.half * self.half
        } else {
            dx.abs() <= self.half && dy.abs() <= self.half
        }
    }
    /// Interiors overlap (touching does not count).
    pub fn overlaps(&self, o: &Footprint) -> bool {
        let (dx, dy) = ((self.x - o.x).abs(), (self.y - o.y).abs());
        match (self.round, o.round) {
            (false, false) => dx < self.half + o.half - EPS && dy < self.half + o.half - EPS,
            (true, true) => {
                let r = self.half + o.half - EPS;
                dx * dx + dy * dy < r * r
            }
            _ => {
                let (c, s) = if self.round { (self, o) } else { (o, self) };
                let qx = (c.x - s.x).clamp(-s.half, s.half) + s.x;
                let qy = (c.y - s.y).clamp(-s.half, s.half) + s.y;
                let (ex, ey) = (c.x - qx, c.y - qy);
                let r = c.half - EPS;
                r > 0.0 && ex * ex + ey * ey < r * r
            }
        }
    }
    /// `self` lies entirely inside `o`.
    pub fn inside(&self, o: &Footprint) -> bool {
        let (dx, dy) = ((self.x - o.x).abs(), (self.y - o.y).abs());
        match (self.round, o.round) {
            (_, false) => dx + self.half <= o.half + EPS && dy + self.half <= o.half + EPS,
            (true, true) => (dx * dx + dy * dy).sqrt() + self.half <= o.half + EPS,
            (false, true) => {
                let fx = dx + self.half;
                let fy = dy + self.half;
                (fx * fx + fy * fy).sqrt() <= o.half + EPS
            }
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Gripper {
    /// Fingertip centre, metres.
    pub pos: [f32; 3],
    pub yaw: f32,
    pub closed: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct World {
    pub objects: Vec<Object>,
    pub gripper: Gripper,
    pub held: Option<usize>,
    /// Steps taken so far.
    pub steps: usize,
}

/// A body moving with the gripper during a step.
#[derive(Clone, Copy)]
struct Body {
    fp: Footprint,
    z0: f32,
    z1: f32,
}

impl World {
    pub fn new(objects: Vec<Object>, gripper_pos: [f32; 3], yaw: f32) -> Self {
        let mut pos = gripper_pos;
        for (p, (lo, hi)) in pos.iter_mut().zip(WORKSPACE_MIN.iter().zip(WORKSPACE_MAX)) {
            *p = p.clamp(*lo, hi);
        }
        Self {
            objects,
            gripper: Gripper {
                pos,
                yaw,
                closed: false,
            },
            held: None,
            steps: 0,
        }
    }

    /// Finger opening, metres: open width, what the fingers pinch of the held object (a
    /// block's width, a container's wall, since containers are grasped by the rim), or 0 when
    /// closed empty. A held bowl must not read as an open gripper in the proprio state.
    pub fn gripper_width(&self) -> f32 {
        match (self.gripper.closed, self.held) {
            (false, _) => GRIPPER_OPEN_WIDTH,
            (true, Some(i)) => self.objects.get(i).map_or(0.0, |o| {
                if o.kind.is_container() {
                    WALL
                } else {
                    (2.0 * o.half).min(GRIPPER_OPEN_WIDTH)
                }
            }),
            (true, None) => 0.0,
        }
    }

    /// The 8-D proprio state like LIBERO's: eef position (3), axis-angle (3) of a gripper
    /// pointing down rotated by yaw, finger positions (2).
    pub fn proprio(&self) -> [f32; 8] {
        let g = &self.gripper;
        let half = 0.5 * g.yaw;
        let pi = std::f32::consts::PI;
        let w = 0.5 * self.gripper_width();
        [
            g.pos[0],
            g.pos[1],
            g.pos[2],
            pi * half.cos(),
            pi * half.sin(),
            0.0,
            w,
            -w,
        ]
    }

    /// Indices moving with the gripper: the held object and everything resting on it.
    pub fn moving_set(&self) -> Vec<usize> {
        let mut set: Vec<usize> = self.held.into_iter().collect();
        let mut k = 0;
        while k < set.len() {
            let p = set[k];
            for (i, o) in self.objects.iter().enumerate() {
                let rests = matches!(o.support, Support::On(j) | Support::In(j) if j == p);
                if rests && !set.contains(&i) {
                    set.push(i);
                }
            }
            k += 1;
        }
        set
    }

    fn bodies(&self, moving: &[usize], with_tip: bool) -> Vec<Body> {
        let mut b: Vec<Body> = moving
            .iter()
            .map(|&i| {
                let o = &self.objects[i];
                Body {
                    fp: o.fp(),
                    z0: o.pos[2],
                    z1: o.top(),
                }
            })
            .collect();
        if with_tip {
            let p = self.gripper.pos;
            b.push(Body {
                fp: Footprint {
                    x: p[0],
                    y: p[1],
                    half: TIP_HALF,
                    round: false,
                },
                z0: p[2],
                z1: p[2] + FINGER_LEN,
            });
        }
        b
    }

    /// Does body `b` interpenetrate static object `s`?
    fn collides(b: &Body, s: &Object) -> bool {
        if !b.fp.overlaps(&s.fp()) {
            return false;
        }
        if b.z0 >= s.top() - EPS || b.z1 <= s.pos[2] + EPS {
            return false;
        }
        // Inside a container's cavity is free space.
        !(s.kind.is_container() && b.fp.inside(&s.inner_fp()) && b.z0 >= s.inner_floor() - EPS)
    }

    fn any_collision(&self, bodies: &[Body], moving: &[usize]) -> bool {
        bodies.iter().any(|b| {
            self.objects
                .iter()
                .enumerate()
                .any(|(i, s)| !moving.contains(&i) && Self::collides(b, s))
        })
    }

    /// The lowest the bodies can go (as a z offset ≤ 0) and what stops them:
    /// `None` = the table, `Some((i, inside))` = object `i`'s top or (inside) cavity floor.
    fn descent_limit(&self, bodies: &[Body], moving: &[usize]) -> (f32, Option<(usize, bool)>) {
        let mut best = f32::NEG_INFINITY;
        let mut what = None;
        for b in bodies {
            let table = -b.z0;
            if table > best {
                best = table;
                what = None;
            }
            for (i, s) in self.objects.iter().enumerate() {
                if moving.contains(&i) || !b.fp.overlaps(&s.fp()) {
                    continue;
                }
                let inside = s.kind.is_container()
                    && b.fp.inside(&s.inner_fp())
                    && b.z0 >= s.inner_floor() - EPS;
                let surface = if inside { s.inner_floor() } else { s.top() };
                if b.z0 < surface - EPS {
                    continue; // already below this surface (beside it or under nothing)
                }
                let d = surface - b.z0;
                if d > best + 1e-6 || (d > best - 1e-6 && what.is_none()) {
                    best = d;
                    what = Some((i, inside));
                }
            }
        }
        (best.min(0.0), what)
    }

    fn translate(&mut self, moving: &[usize], d: [f32; 3]) {
        for (p, dk) in self.gripper.pos.iter_mut().zip(d) {
            *p += dk;
        }
        for &i in moving {
            for (p, dk) in self.objects[i].pos.iter_mut().zip(d) {
                *p += dk;
            }
        }
    }

    /// Indices in `held` and supports refer to existing objects; sizes and positions are finite.
    pub fn check(&self) -> Result<(), SimError> {
        let n = self.objects.len();
        if let Some(h) = self.held.filter(|&h| h >= n) {
            return Err(SimError::InvalidWorld(format!("held object {h} of {n}")));
        }
        for (i, o) in self.objects.iter().enumerate() {
            if let Support::On(j) | Support::In(j) = o.support {
                if j >= n || j == i {
                    return Err(SimError::InvalidWorld(format!(
                        "object {i} rests on object {j} of {n}"
                    )));
                }
            }
            let finite =
                o.pos.iter().all(|v| v.is_finite()) && o.half.is_finite() && o.height.is_finite();
            if !finite || o.half <= 0.0 || o.height <= 0.0 {
                return Err(SimError::InvalidWorld(format!(
                    "object {i} has a bad size or position"
                )));
            }
        }
        if !self.gripper.pos.iter().all(|v| v.is_finite()) || !self.gripper.yaw.is_finite() {
            return Err(SimError::InvalidWorld("gripper pose is not finite".into()));
        }
        Ok(())
    }

    /// Advance one step. Errors (and changes nothing) if an action component is not finite.
    pub fn step(&mut self, action: &Action) -> Result<(), SimError> {
        for (index, &value) in action.iter().enumerate() {
            if !value.is_finite() {
                return Err(SimError::NonFiniteAction { index, value });
            }
        }
        self.check()?;
        let a: Vec<f32> = action.iter().map(|v| v.clamp(-1.0, 1.0)).collect();
        let moving = self.moving_set();
        let p = self.gripper.pos;
        let mut target = [0.0f32; 3];
        for k in 0..3 {
            target[k] = (p[k] + a[k] * MAX_DELTA_POS).clamp(WORKSPACE_MIN[k], WORKSPACE_MAX[k]);
        }
        // Horizontal move; axis by axis so sliding along an obstacle works.
        for k in 0..2 {
            let mut d = [0.0; 3];
            d[k] = target[k] - self.gripper.pos[k];
            if d[k] == 0.0 {
                continue;
            }
            self.translate(&moving, d);
            if self.any_collision(&self.bodies(&moving, true), &moving) {
                d[k] = -d[k];
                self.translate(&moving, d);
            }
        }
        // Vertical move.
        let dz = target[2] - self.gripper.pos[2];
        if dz < 0.0 {
            let (limit, _) = self.descent_limit(&self.bodies(&moving, true), &moving);
            self.translate(&moving, [0.0, 0.0, dz.max(limit)]);
        } else if dz > 0.0 {
            self.translate(&moving, [0.0, 0.0, dz]);
            if self.any_collision(&self.bodies(&moving, true), &moving) {
                self.translate(&moving, [0.0, 0.0, -dz]);
            }
        }
        // Rotation: yaw only.
        let pi = std::f32::consts::PI;
        let mut yaw = self.gripper.yaw + a[5] * MAX_DELTA_YAW;
        if yaw > pi {
            yaw -= 2.0 * pi;
        } else if yaw < -pi {
            yaw += 2.0 * pi;
        }
        self.gripper.yaw = yaw;
        // Gripper.
        if a[6] > 0.0 && !self.gripper.closed {
            self.gripper.closed = true;
            self.try_grasp();
        } else if a[6] < 0.0 && self.gripper.closed {
            self.gripper.closed = false;
            self.release();
        }
        self.steps += 1;
        Ok(())
    }

    /// The object a closing gripper would pick up now, if any: a graspable object whose
    /// footprint holds the fingertip, with the tip between its bottom and just above its top,
    /// and nothing stacked on it (bowls may carry what is inside them). Highest top wins.
    pub fn grasp_candidate(&self) -> Option<usize> {
        let p = self.gripper.pos;
        let mut best: Option<usize> = None;
        for (i, o) in self.objects.iter().enumerate() {
            if !o.kind.graspable() || Some(i) == self.held {
                continue;
            }
            let mut zone = o.fp();
            if !o.kind.is_container() {
                zone.half *= 0.9;
            }
            if !zone.contains_point(p[0], p[1]) {
                continue;
            }
            if p[2] < o.pos[2] - 0.001 || p[2] > o.top() + 0.015 {
                continue;
            }
            let covered = self.objects.iter().any(|t| t.support == Support::On(i));
            if covered {
                continue;
            }
            if best.is_none_or(|b| o.top() > self.objects[b].top()) {
                best = Some(i);
            }
        }
        best
    }

    fn try_grasp(&mut self) {
        if let Some(i) = self.grasp_candidate() {
            self.held = Some(i);
            self.objects[i].support = Support::Held;
        }
    }

    fn release(&mut self) {
        let Some(h) = self.held.take() else { return };
        // The held object's dependents keep their support; drop the whole set.
        self.objects[h].support = Support::Table;
        let mut moving = vec![h];
        // everything transitively resting on h
        let mut k = 0;
        while k < moving.len() {
            let p = moving[k];
            for (i, o) in self.objects.iter().enumerate() {
                let rests = matches!(o.support, Support::On(j) | Support::In(j) if j == p);
                if rests && !moving.contains(&i) {
                    moving.push(i);
                }
            }
            k += 1;
        }
        let bodies = self.bodies(&[h], false);
        let (dz, what) = self.descent_limit(&bodies, &moving);
        for &i in &moving {
            self.objects[i].pos[2] += dz;
        }
        self.objects[h].support = match what {
            None => Support::Table,
            Some((i, true)) => Support::In(i),
            Some((i, false)) => Support::On(i),
        };
    }

    /// `a` rests on top of `b`, centred over it, and is not held.
    pub fn is_on(&self, a: usize, b: usize) -> bool {
        let (Some(oa), Some(ob)) = (self.objects.get(a), self.objects.get(b)) else {
            return false;
        };
        a != b
            && self.held != Some(a)
            && (oa.pos[2] - ob.top()).abs() < 1e-3
            && ob.fp().contains_point(oa.pos[0], oa.pos[1])
    }

    /// `a` rests inside container `c`'s cavity (on its floor or on something in it, below
    /// the rim), and is not held.
    pub fn is_in(&self, a: usize, c: usize) -> bool {
        let (Some(oa), Some(oc)) = (self.objects.get(a), self.objects.get(c)) else {
            return false;
        };
        a != c
            && oc.kind.is_container()
            && self.held != Some(a)
            && oc.inner_fp().contains_point(oa.pos[0], oa.pos[1])
            && oa.pos[2] >= oc.inner_floor() - 1e-3
            && oa.pos[2] < oc.top()
            && self.rests(a)
    }

    /// `a`'s bottom lies on the highest surface below it (table, a top, or a cavity floor).
    fn rests(&self, a: usize) -> bool {
        let o = &self.objects[a];
        let fp = o.fp();
        let mut best = 0.0f32;
        for (i, s) in self.objects.iter().enumerate() {
            if i == a || !fp.overlaps(&s.fp()) {
                continue;
            }
            let inside = s.kind.is_container() && fp.inside(&s.inner_fp());
            let surface = if inside { s.inner_floor() } else { s.top() };
            if surface <= o.pos[2] + 1e-3 {
                best = best.max(surface);
            }
        }
        (o.pos[2] - best).abs() < 1e-3
    }

    /// Height of the surface an object footprint would land on at (x, y), ignoring `skip`.
    pub fn surface_under(&self, obj: usize, x: f32, y: f32, skip: &[usize]) -> f32 {
        let Some(o) = self.objects.get(obj) else {
            return 0.0;
        };
        let fp = Footprint { x, y, ..o.fp() };
        let mut best = 0.0f32;
        for (i, s) in self.objects.iter().enumerate() {
            if skip.contains(&i) || !fp.overlaps(&s.fp()) {
                continue;
            }
            let inside = s.kind.is_container() && fp.inside(&s.inner_fp());
            best = best.max(if inside { s.inner_floor() } else { s.top() });
        }
        best
    }

    /// Would object `obj`'s footprint at (x, y) fit inside container `c` without overlapping
    /// the other objects already there (ignoring `skip`)?
    pub fn fits_in(&self, obj: usize, c: usize, x: f32, y: f32, skip: &[usize]) -> bool {
        let (Some(o), Some(oc)) = (self.objects.get(obj), self.objects.get(c)) else {
            return false;
        };
        let fp = Footprint { x, y, ..o.fp() };
        if !fp.inside(&oc.inner_fp()) {
            return false;
        }
        !self.objects.iter().enumerate().any(|(i, s)| {
            i != c && !skip.contains(&i) && s.pos[2] < oc.top() && fp.overlaps(&s.fp())
        })
    }

    /// Do the footprints of `a` and `b` overlap (used when sampling layouts)?
    pub fn footprints_overlap(a: &Object, b: &Object, margin: f32) -> bool {
        let mut fa = a.fp();
        fa.half += margin;
        fa.overlaps(&b.fp())
    }
}
