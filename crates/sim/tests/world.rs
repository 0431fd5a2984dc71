//! Kinematic rules: grasp, release onto / into, stacking, no interpenetration, bounds.

use sim::world::{
    Color, Kind, Object, Size, Support, World, MAX_DELTA_POS, WORKSPACE_MAX, WORKSPACE_MIN,
};

fn at(kind: Kind, color: Color, size: Size, x: f32, y: f32) -> Object {
    let mut o = Object::new(kind, color, size);
    o.pos = [x, y, 0.0];
    o
}

/// Drive the fingertip towards `target` keeping the gripper command `grip` (up to 200 steps).
fn go(w: &mut World, target: [f32; 3], grip: f32) {
    for _ in 0..200 {
        let p = w.gripper.pos;
        let mut a = [0.0f32; 7];
        for k in 0..3 {
            a[k] = ((target[k] - p[k]) / MAX_DELTA_POS).clamp(-1.0, 1.0);
        }
        a[6] = grip;
        if a.iter().take(3).all(|v| v.abs() < 1e-4) {
            break;
        }
        let before = w.gripper.pos;
        w.step(&a).unwrap();
        if before == w.gripper.pos {
            break; // blocked
        }
    }
}

fn grip(w: &mut World, g: f32) {
    w.step(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, g]).unwrap();
}

fn pick(w: &mut World, i: usize) {
    let o = w.objects[i].clone();
    let gx = if o.kind.is_container() {
        o.pos[0] + o.inner_half()
    } else {
        o.pos[0]
    };
    go(w, [w.gripper.pos[0], w.gripper.pos[1], 0.2], -1.0);
    go(w, [gx, o.pos[1], 0.2], -1.0);
    go(w, [gx, o.pos[1], o.top()], -1.0);
    grip(w, 1.0);
}

fn place(w: &mut World, x: f32, y: f32) {
    let h = w.held.unwrap();
    let off = [
        w.gripper.pos[0] - w.objects[h].pos[0],
        w.gripper.pos[1] - w.objects[h].pos[1],
    ];
    go(w, [w.gripper.pos[0], w.gripper.pos[1], 0.25], 1.0);
    go(w, [x + off[0], y + off[1], 0.25], 1.0);
    grip(w, -1.0);
}

fn scene() -> World {
    World::new(
        vec![
            at(Kind::Block, Color::Red, Size::Small, -0.15, 0.0),
            at(Kind::Block, Color::Blue, Size::Small, 0.0, 0.0),
            at(Kind::Bowl, Color::Black, Size::Small, 0.15, 0.0),
            at(Kind::Plate, Color::White, Size::Small, 0.0, 0.18),
            at(Kind::Box, Color::Brown, Size::Large, -0.2, 0.2),
        ],
        [0.0, -0.1, 0.2],
        0.0,
    )
}

#[test]
fn grasp_lifts_block_and_empty_close_does_not() {
    let mut w = scene();
    // closing far from everything grasps nothing
    grip(&mut w, 1.0);
    assert!(w.gripper.closed && w.held.is_none());
    grip(&mut w, -1.0);
    pick(&mut w, 0);
    assert_eq!(w.held, Some(0));
    assert_eq!(w.objects[0].support, Support::Held);
    go(&mut w, [-0.15, 0.0, 0.2], 1.0);
    assert!(
        w.objects[0].pos[2] > 0.1,
        "held block moves up with the gripper"
    );
    // width reported in proprio equals the block width
    let s = w.proprio();
    assert!((s[6] - s[7] - 0.04).abs() < 1e-5);
}

#[test]
fn a_held_bowl_does_not_read_as_an_open_gripper() {
    let mut w = scene();
    let open = w.proprio()[6];
    pick(&mut w, 2);
    assert_eq!(w.held, Some(2));
    // pinched by the rim: the fingers are a wall's thickness apart, not the bowl's width
    let s = w.proprio();
    assert!((s[6] - s[7] - sim::world::WALL).abs() < 1e-6, "{s:?}");
    assert!(open - s[6] > 0.03, "open {open}, holding the bowl {}", s[6]);
}

#[test]
fn plates_and_boxes_are_not_graspable() {
    let mut w = scene();
    go(&mut w, [0.0, 0.18, 0.2], -1.0);
    go(&mut w, [0.0, 0.18, 0.0], -1.0);
    assert!(
        (w.gripper.pos[2] - w.objects[3].top()).abs() < 1e-4,
        "tip rests on the plate"
    );
    grip(&mut w, 1.0);
    assert_eq!(w.held, None);
}

#[test]
fn release_onto_table_plate_block_and_into_bowl_and_box() {
    let mut w = scene();
    pick(&mut w, 0);
    place(&mut w, 0.0, 0.18);
    assert_eq!(w.held, None);
    assert_eq!(w.objects[0].support, Support::On(3));
    assert!(w.is_on(0, 3));
    assert!((w.objects[0].pos[2] - w.objects[3].top()).abs() < 1e-5);

    pick(&mut w, 0);
    place(&mut w, 0.15, 0.0);
    assert_eq!(w.objects[0].support, Support::In(2));
    assert!(w.is_in(0, 2));
    assert!((w.objects[0].pos[2] - w.objects[2].inner_floor()).abs() < 1e-5);

    pick(&mut w, 0);
    place(&mut w, -0.2, 0.2);
    assert!(w.is_in(0, 4));
    assert!(!w.is_in(0, 2));

    pick(&mut w, 0);
    place(&mut w, 0.25, -0.15);
    assert_eq!(w.objects[0].support, Support::Table);
    assert_eq!(w.objects[0].pos[2], 0.0);
}

#[test]
fn stacking_and_covered_blocks() {
    let mut w = scene();
    pick(&mut w, 0);
    place(&mut w, 0.0, 0.0);
    assert!(w.is_on(0, 1), "red stacked on blue");
    assert!((w.objects[0].pos[2] - 0.04).abs() < 1e-5);
    // grasping at the stack picks the top block, never the covered one
    pick(&mut w, 1);
    assert_eq!(w.held, Some(0));
    place(&mut w, 0.2, -0.15);
    assert!(!w.is_on(0, 1));
    // a block dropped off-centre onto a block is not "on" it
    pick(&mut w, 0);
    place(&mut w, 0.03, 0.0);
    assert!(!w.is_on(0, 1));
}

#[test]
fn bowl_carries_its_contents() {
    let mut w = scene();
    pick(&mut w, 0);
    place(&mut w, 0.15, 0.0);
    assert!(w.is_in(0, 2));
    pick(&mut w, 2);
    assert_eq!(w.held, Some(2));
    place(&mut w, 0.0, 0.18);
    assert!(w.is_on(2, 3), "bowl on plate");
    assert!(w.is_in(0, 2), "block still in the bowl");
}

#[test]
fn no_interpenetration() {
    let mut w = scene();
    // the empty fingertip cannot go into a block
    go(&mut w, [0.0, 0.0, 0.2], -1.0);
    go(&mut w, [0.0, 0.0, 0.0], -1.0);
    assert!((w.gripper.pos[2] - 0.04).abs() < 1e-4);
    // a carried block cannot be pushed sideways through another block
    pick(&mut w, 0);
    go(&mut w, [-0.15, 0.0, 0.01], 1.0);
    go(&mut w, [0.1, 0.0, 0.01], 1.0);
    let (a, b) = (&w.objects[0], &w.objects[1]);
    assert!(
        b.pos[0] - a.pos[0] >= a.half + b.half - 1e-3,
        "stopped beside: {:?}",
        a.pos
    );
    // and cannot be lowered into it
    go(&mut w, [-0.15, 0.0, 0.2], 1.0);
    go(&mut w, [0.0, 0.0, 0.2], 1.0);
    go(&mut w, [0.0, 0.0, 0.0], 1.0);
    assert!(w.objects[0].pos[2] >= w.objects[1].top() - 1e-4);
}

#[test]
fn workspace_bounds_and_bounded_deltas() {
    let mut w = scene();
    for _ in 0..200 {
        w.step(&[10.0, -10.0, 10.0, 0.0, 0.0, 5.0, 0.0]).unwrap();
        let p = w.gripper.pos;
        for k in 0..3 {
            assert!(p[k] >= WORKSPACE_MIN[k] - 1e-6 && p[k] <= WORKSPACE_MAX[k] + 1e-6);
        }
    }
    assert!((w.gripper.pos[0] - WORKSPACE_MAX[0]).abs() < 1e-6);
    assert!((w.gripper.pos[1] - WORKSPACE_MIN[1]).abs() < 1e-6);
    let before = w.gripper.pos;
    w.step(&[-1.0, 1.0, -1.0, 0.0, 0.0, 0.0, 0.0]).unwrap();
    for (now, was) in w.gripper.pos.iter().zip(before) {
        assert!(((now - was).abs() - MAX_DELTA_POS).abs() < 1e-5);
    }
    // the tip never goes below the table
    for _ in 0..100 {
        w.step(&[0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0]).unwrap();
    }
    assert!(w.gripper.pos[2] >= 0.0);
}

#[test]
fn non_finite_actions_are_errors_and_change_nothing() {
    let mut w = scene();
    let before = w.clone();
    let e = w
        .step(&[0.0, f32::NAN, 0.0, 0.0, 0.0, 0.0, 0.0])
        .unwrap_err();
    assert!(e.to_string().contains("component 1"), "{e}");
    assert_eq!(w, before);
    assert!(w
        .step(&[f32::INFINITY, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        .is_err());
}

#[test]
fn invalid_worlds_are_errors_not_panics() {
    let mut w = scene();
    w.held = Some(42);
    let e = w.step(&[0.0; 7]).unwrap_err();
    assert!(e.to_string().contains("held object 42"), "{e}");
    assert_eq!(w.proprio()[6], 0.04);
    let mut w = scene();
    w.objects[0].support = Support::On(9);
    assert!(w.step(&[0.0; 7]).is_err());
    let mut w = scene();
    w.objects[1].pos[0] = f32::NAN;
    assert!(w.step(&[0.0; 7]).is_err());
    // the expert given a world of another task stays put instead of indexing out of range
    let task = sim::Suite::Long.task(2).unwrap();
    let mut e = sim::Expert::new(task, 0.0, 0);
    let (a, cot) = e.act(&World::new(vec![], [0.0, 0.0, 0.2], 0.0));
    assert_eq!(a, [0.0; 7]);
    assert!(cot.contains("does not match"));
    assert!(!sim::Suite::Long
        .task(2)
        .unwrap()
        .success(&World::new(vec![], [0.0, 0.0, 0.2], 0.0)));
}
