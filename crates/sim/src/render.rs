//! A CPU ray caster of boxes and (hollow) cylinders: agent-view and wrist cameras, RGB with
//! Lambert shading and blob shadows, and depth along the optical axis.

use crate::world::{Kind, World, FINGER_LEN, TABLE_HALF, WALL};
use crate::SimError;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Depth written where a ray hits nothing, metres.
pub const FAR: f32 = 10.0;
/// Default resolution (width = height).
pub const DEFAULT_RES: u32 = 64;
const GROUND_Z: f32 = -0.75;

/// Row-major RGB8, `width * height * 3` bytes.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

/// Row-major depth along the camera's optical axis, metres.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DepthImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

impl RgbImage {
    pub fn to_image(&self) -> image::RgbImage {
        image::RgbImage::from_raw(self.width, self.height, self.data.clone())
            .unwrap_or_else(|| image::RgbImage::new(self.width, self.height))
    }
    pub fn save_png(&self, path: &Path) -> Result<(), SimError> {
        save_rgb(&self.to_image(), path)
    }
}

/// Writes an image as a file (PNG by its extension).
pub(crate) fn save_rgb(img: &image::RgbImage, path: &Path) -> Result<(), SimError> {
    img.save(path).map_err(|source| SimError::Image {
        path: path.to_path_buf(),
        source,
    })
}

impl DepthImage {
    /// Millimetres, saturating at u16::MAX.
    pub fn to_mm(&self) -> Vec<u16> {
        self.data
            .iter()
            // `as` saturates (negative and NaN give 0), so this rounds and clamps
            .map(|&d| (d * 1000.0 + 0.5) as u16)
            .collect()
    }
    /// Near = bright, far = dark, over the finite depths of this image; misses are black.
    pub fn visualize(&self) -> RgbImage {
        // Range: nearest depth to the 85th percentile, so the far background saturates and the
        // table-top heights get the contrast.
        let mut finite: Vec<f32> = self.data.iter().copied().filter(|&d| d < FAR).collect();
        finite.sort_by(|a, b| a.total_cmp(b));
        let lo = finite.first().copied().unwrap_or(0.0);
        let hi = finite.get(finite.len() * 85 / 100).copied().unwrap_or(1.0);
        let span = (hi - lo).max(1e-6);
        // Half linear, half rank-equalised, so both absolute range and small steps show.
        let rank = |d: f32| finite.partition_point(|&x| x < d) as f32 / finite.len().max(1) as f32;
        let mut data = Vec::with_capacity(self.data.len() * 3);
        for &d in &self.data {
            let v = if d >= FAR {
                0.0
            } else {
                0.5 * (1.0 - (d - lo) / span).clamp(0.0, 1.0) + 0.5 * (1.0 - rank(d))
            };
            // a warm-to-cool ramp so small height differences stay visible
            let r = (255.0 * v.powf(0.8)) as u8;
            let g = (255.0 * v * v) as u8;
            let b = (255.0 * (0.35 + 0.65 * v) * (1.0 - v * 0.6)) as u8;
            data.extend_from_slice(&[r, g, if d >= FAR { 0 } else { b }]);
        }
        RgbImage {
            width: self.width,
            height: self.height,
            data,
        }
    }
    pub fn save_png_mm(&self, path: &Path) -> Result<(), SimError> {
        let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(
            self.width,
            self.height,
            self.to_mm(),
        )
        .ok_or_else(|| SimError::Config("depth buffer size mismatch".into()))?;
        img.save(path).map_err(|source| SimError::Image {
            path: path.to_path_buf(),
            source,
        })
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum View {
    Agent,
    Wrist,
}

/// A pinhole camera; rays `fwd + u*right + v*up` have unit forward component, so the ray
/// parameter is the depth.
#[derive(Clone, Copy, Debug)]
pub struct Camera {
    pub pos: [f32; 3],
    fwd: [f32; 3],
    right: [f32; 3],
    up: [f32; 3],
    focal: f32,
    width: u32,
    height: u32,
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn norm(a: [f32; 3]) -> [f32; 3] {
    let l = dot(a, a).sqrt().max(1e-12);
    [a[0] / l, a[1] / l, a[2] / l]
}

/// Vertical field of view of the agent-view camera, degrees.
pub const AGENT_FOV_Y_DEG: f32 = 52.0;
/// Vertical field of view of the wrist camera, degrees.
pub const WRIST_FOV_Y_DEG: f32 = 75.0;

/// The focal length in pixels of a camera `height` pixels high with this vertical field of
/// view. Pixel (i, j) (column, row) looks along `(u, v, 1)` in the camera frame (x right, y up,
/// z forward) with `u = (i + 0.5 - width/2) / focal`, `v = (height/2 - j - 0.5) / focal`, and
/// its depth is the z of the point it sees.
pub fn focal_px(fov_y_deg: f32, height: u32) -> f32 {
    0.5 * height as f32 / (0.5 * fov_y_deg.to_radians()).tan()
}

impl Camera {
    pub fn look_at(
        pos: [f32; 3],
        at: [f32; 3],
        up_hint: [f32; 3],
        fov_y_deg: f32,
        width: u32,
        height: u32,
    ) -> Self {
        let fwd = norm(sub(at, pos));
        let right = norm(cross(fwd, up_hint));
        let up = cross(right, fwd);
        let focal = focal_px(fov_y_deg, height);
        Self {
            pos,
            fwd,
            right,
            up,
            focal,
            width,
            height,
        }
    }

    /// The agent-view camera: in front of the table, looking down at about 40 degrees.
    pub fn agent(width: u32, height: u32) -> Self {
        Self::look_at(
            [0.0, -0.42, 0.46],
            [0.0, 0.08, 0.0],
            [0.0, 0.0, 1.0],
            AGENT_FOV_Y_DEG,
            width,
            height,
        )
    }

    /// The wrist camera: on the hand behind the fingers, looking down past the fingertips.
    pub fn wrist(world: &World, width: u32, height: u32) -> Self {
        let g = &world.gripper;
        let (s, c) = g.yaw.sin_cos();
        let rot = |x: f32, y: f32| [c * x - s * y, s * x + c * y];
        let b = rot(0.0, -0.04);
        let f = rot(0.0, 0.07);
        let pos = [g.pos[0] + b[0], g.pos[1] + b[1], g.pos[2] + 0.15];
        let at = [g.pos[0] + f[0], g.pos[1] + f[1], g.pos[2] - 0.08];
        let up = [f[0], f[1], 0.0];
        Self::look_at(pos, at, up, WRIST_FOV_Y_DEG, width, height)
    }

    fn ray(&self, px: u32, py: u32) -> [f32; 3] {
        let u = (px as f32 + 0.5 - 0.5 * self.width as f32) / self.focal;
        let v = (0.5 * self.height as f32 - py as f32 - 0.5) / self.focal;
        [
            self.fwd[0] + u * self.right[0] + v * self.up[0],
            self.fwd[1] + u * self.right[1] + v * self.up[1],
            self.fwd[2] + u * self.right[2] + v * self.up[2],
        ]
    }

    /// Pixel coordinates and depth of a world point.
    fn project(&self, p: [f32; 3]) -> (f32, f32, f32) {
        let q = sub(p, self.pos);
        let z = dot(q, self.fwd);
        let u = dot(q, self.right) / z * self.focal + 0.5 * self.width as f32;
        let v = 0.5 * self.height as f32 - dot(q, self.up) / z * self.focal;
        (u, v, z)
    }
}

#[derive(Clone, Copy, Debug)]
enum Shape {
    /// Box rotated by yaw about z: centre, half extents, cos, sin.
    Box {
        c: [f32; 3],
        h: [f32; 3],
        cs: f32,
        sn: f32,
    },
    /// Vertical cylinder; `r_in > 0` makes it a tube (a bowl wall).
    Cyl {
        c: [f32; 2],
        z0: f32,
        z1: f32,
        r: f32,
        r_in: f32,
    },
}

#[derive(Clone, Copy, Debug)]
struct Prim {
    shape: Shape,
    color: [f32; 3],
    lo: [f32; 3],
    hi: [f32; 3],
    in_wrist: bool,
}

impl Prim {
    fn cuboid(c: [f32; 3], h: [f32; 3], yaw: f32, color: [f32; 3], in_wrist: bool) -> Self {
        let (sn, cs) = yaw.sin_cos();
        let ex = (cs * h[0]).abs() + (sn * h[1]).abs();
        let ey = (sn * h[0]).abs() + (cs * h[1]).abs();
        Prim {
            shape: Shape::Box { c, h, cs, sn },
            color,
            lo: [c[0] - ex, c[1] - ey, c[2] - h[2]],
            hi: [c[0] + ex, c[1] + ey, c[2] + h[2]],
            in_wrist,
        }
    }
    fn cyl(
        c: [f32; 2],
        z0: f32,
        z1: f32,
        r: f32,
        r_in: f32,
        color: [f32; 3],
        in_wrist: bool,
    ) -> Self {
        Prim {
            shape: Shape::Cyl { c, z0, z1, r, r_in },
            color,
            lo: [c[0] - r, c[1] - r, z0],
            hi: [c[0] + r, c[1] + r, z1],
            in_wrist,
        }
    }

    fn hit(&self, o: [f32; 3], d: [f32; 3]) -> Option<(f32, [f32; 3])> {
        const EPS: f32 = 1e-5;
        match self.shape {
            Shape::Box { c, h, cs, sn } => {
                let q = sub(o, c);
                let lo = [cs * q[0] + sn * q[1], -sn * q[0] + cs * q[1], q[2]];
                let ld = [cs * d[0] + sn * d[1], -sn * d[0] + cs * d[1], d[2]];
                let (mut tn, mut tf, mut axis, mut sign) = (f32::MIN, f32::MAX, 0usize, 1.0f32);
                for k in 0..3 {
                    if ld[k].abs() < 1e-12 {
                        if lo[k].abs() > h[k] {
                            return None;
                        }
                        continue;
                    }
                    let inv = 1.0 / ld[k];
                    let mut t1 = (-h[k] - lo[k]) * inv;
                    let mut t2 = (h[k] - lo[k]) * inv;
                    let mut s = -1.0;
                    if t1 > t2 {
                        std::mem::swap(&mut t1, &mut t2);
                        s = 1.0;
                    }
                    if t1 > tn {
                        tn = t1;
                        axis = k;
                        sign = s;
                    }
                    tf = tf.min(t2);
                }
                if tn > tf || tn < EPS {
                    return None;
                }
                let mut ln = [0.0; 3];
                ln[axis] = sign;
                Some((
                    tn,
                    [cs * ln[0] - sn * ln[1], sn * ln[0] + cs * ln[1], ln[2]],
                ))
            }
            Shape::Cyl { c, z0, z1, r, r_in } => {
                let (ox, oy) = (o[0] - c[0], o[1] - c[1]);
                let mut best: Option<(f32, [f32; 3])> = None;
                let mut take = |t: f32, n: [f32; 3]| {
                    if t > EPS && best.is_none_or(|(b, _)| t < b) {
                        best = Some((t, n));
                    }
                };
                if d[2].abs() > 1e-12 {
                    for (z, nz) in [(z1, 1.0f32), (z0, -1.0)] {
                        let t = (z - o[2]) / d[2];
                        let (px, py) = (ox + t * d[0], oy + t * d[1]);
                        let rr = px * px + py * py;
                        if rr <= r * r && rr >= r_in * r_in {
                            take(t, [0.0, 0.0, nz]);
                        }
                    }
                }
                let a = d[0] * d[0] + d[1] * d[1];
                if a > 1e-12 {
                    let b = ox * d[0] + oy * d[1];
                    let cc = ox * ox + oy * oy - r * r;
                    let disc = b * b - a * cc;
                    if disc >= 0.0 {
                        let t = (-b - disc.sqrt()) / a;
                        let z = o[2] + t * d[2];
                        if z >= z0 && z <= z1 {
                            let (px, py) = (ox + t * d[0], oy + t * d[1]);
                            take(t, [px / r, py / r, 0.0]);
                        }
                    }
                    if r_in > 0.0 {
                        let cc = ox * ox + oy * oy - r_in * r_in;
                        let disc = b * b - a * cc;
                        if disc >= 0.0 {
                            let t = (-b + disc.sqrt()) / a;
                            let z = o[2] + t * d[2];
                            if z >= z0 && z <= z1 {
                                let (px, py) = (ox + t * d[0], oy + t * d[1]);
                                take(t, [-px / r_in, -py / r_in, 0.0]);
                            }
                        }
                    }
                }
                best
            }
        }
    }
}

/// A shadow caster: footprint and top height.
#[derive(Clone, Copy)]
struct Caster {
    x: f32,
    y: f32,
    half: f32,
    round: bool,
    top: f32,
}

/// The scene as primitives, built once per world state and shared by both cameras.
pub struct Scene {
    prims: Vec<Prim>,
    casters: Vec<Caster>,
    /// Shadow mask of the table top (z = 0), SHADOW_CELL metres per cell.
    table_shadow: Vec<bool>,
}

const SHADOW_CELL: f32 = 0.005;
const SHADOW_NX: usize = (2.0 * TABLE_HALF[0] / SHADOW_CELL) as usize;
const SHADOW_NY: usize = (2.0 * TABLE_HALF[1] / SHADOW_CELL) as usize;

fn light_dir() -> [f32; 3] {
    norm([-0.35, -0.45, 1.0])
}

fn shade(c: [f32; 3], k: f32) -> [f32; 3] {
    [c[0] * k, c[1] * k, c[2] * k]
}

impl Scene {
    pub fn new(w: &World) -> Self {
        let mut prims = Vec::with_capacity(w.objects.len() * 5 + 4);
        let mut casters = Vec::with_capacity(w.objects.len() + 1);
        for o in &w.objects {
            let col = o.color.rgb();
            let [x, y, z] = o.pos;
            match o.kind {
                Kind::Block => prims.push(Prim::cuboid(
                    [x, y, z + 0.5 * o.height],
                    [o.half, o.half, 0.5 * o.height],
                    0.0,
                    col,
                    true,
                )),
                Kind::Plate => {
                    prims.push(Prim::cyl([x, y], z, o.top(), o.half, 0.0, col, true));
                    // a faint ring so a plate reads as a plate
                    prims.push(Prim::cyl(
                        [x, y],
                        o.top(),
                        o.top() + 0.002,
                        o.half,
                        o.half * 0.8,
                        shade(col, 0.8),
                        true,
                    ));
                }
                Kind::Bowl => {
                    prims.push(Prim::cyl(
                        [x, y],
                        z,
                        o.top(),
                        o.half,
                        o.inner_half(),
                        col,
                        true,
                    ));
                    prims.push(Prim::cyl(
                        [x, y],
                        z,
                        z + WALL,
                        o.inner_half(),
                        0.0,
                        shade(col, 0.85),
                        true,
                    ));
                }
                Kind::Box => {
                    let (h, t, zc) = (o.half, 0.5 * WALL, z + 0.5 * o.height);
                    prims.push(Prim::cuboid(
                        [x, y, z + t],
                        [h - 2.0 * t, h - 2.0 * t, t],
                        0.0,
                        shade(col, 0.8),
                        true,
                    ));
                    for (dx, dy, hx, hy) in [
                        (h - t, 0.0, t, h),
                        (t - h, 0.0, t, h),
                        (0.0, h - t, h - 2.0 * t, t),
                        (0.0, t - h, h - 2.0 * t, t),
                    ] {
                        prims.push(Prim::cuboid(
                            [x + dx, y + dy, zc],
                            [hx, hy, 0.5 * o.height],
                            0.0,
                            col,
                            true,
                        ));
                    }
                }
            }
            casters.push(Caster {
                x,
                y,
                half: o.half,
                round: o.kind.is_round(),
                top: o.top(),
            });
        }
        // Gripper: two fingers and a palm (the palm and stub only in the agent view).
        let g = &w.gripper;
        let (s, c) = g.yaw.sin_cos();
        let half_open = 0.5 * w.gripper_width() + 0.005;
        let finger = [0.30, 0.30, 0.33];
        for side in [-1.0f32, 1.0] {
            let ox = side * half_open;
            prims.push(Prim::cuboid(
                [
                    g.pos[0] + c * ox,
                    g.pos[1] + s * ox,
                    g.pos[2] + 0.5 * FINGER_LEN,
                ],
                [0.005, 0.012, 0.5 * FINGER_LEN],
                g.yaw,
                finger,
                true,
            ));
        }
        let palm_z = g.pos[2] + FINGER_LEN + 0.008;
        prims.push(Prim::cuboid(
            [g.pos[0], g.pos[1], palm_z],
            [half_open + 0.008, 0.016, 0.008],
            g.yaw,
            [0.7, 0.7, 0.72],
            false,
        ));
        // A short wrist stub above the palm (a floating gripper: no arm to hide the table).
        prims.push(Prim::cyl(
            [g.pos[0], g.pos[1]],
            palm_z + 0.008,
            palm_z + 0.05,
            0.014,
            0.0,
            [0.55, 0.56, 0.6],
            false,
        ));
        casters.push(Caster {
            x: g.pos[0],
            y: g.pos[1],
            half: half_open + 0.008,
            round: false,
            top: palm_z + 0.008,
        });
        let mut scene = Self {
            prims,
            casters,
            table_shadow: vec![false; SHADOW_NX * SHADOW_NY],
        };
        scene.rasterize_table_shadow();
        scene
    }

    fn rasterize_table_shadow(&mut self) {
        let l = light_dir();
        let (sx, sy) = (l[0] / l[2], l[1] / l[2]);
        for c in &self.casters {
            // the caster's top face, projected along the light onto z = 0
            let (cx, cy) = (c.x - c.top * sx, c.y - c.top * sy);
            let cell = |v: f32, half: f32, n: usize| {
                (((v + half) / SHADOW_CELL).floor().max(0.0) as usize).min(n - 1)
            };
            let (x0, x1) = (
                cell(cx - c.half, TABLE_HALF[0], SHADOW_NX),
                cell(cx + c.half, TABLE_HALF[0], SHADOW_NX),
            );
            let (y0, y1) = (
                cell(cy - c.half, TABLE_HALF[1], SHADOW_NY),
                cell(cy + c.half, TABLE_HALF[1], SHADOW_NY),
            );
            for iy in y0..=y1 {
                let y = (iy as f32 + 0.5) * SHADOW_CELL - TABLE_HALF[1];
                for ix in x0..=x1 {
                    let x = (ix as f32 + 0.5) * SHADOW_CELL - TABLE_HALF[0];
                    let (dx, dy) = (x - cx, y - cy);
                    let inside = if c.round {
                        dx * dx + dy * dy < c.half * c.half
                    } else {
                        dx.abs() < c.half && dy.abs() < c.half
                    };
                    if inside {
                        self.table_shadow[iy * SHADOW_NX + ix] = true;
                    }
                }
            }
        }
    }

    fn table_in_shadow(&self, x: f32, y: f32) -> bool {
        let ix = ((x + TABLE_HALF[0]) / SHADOW_CELL) as usize;
        let iy = ((y + TABLE_HALF[1]) / SHADOW_CELL) as usize;
        ix < SHADOW_NX && iy < SHADOW_NY && self.table_shadow[iy * SHADOW_NX + ix]
    }

    fn in_shadow(&self, p: [f32; 3], l: [f32; 3]) -> bool {
        let (sx, sy) = (l[0] / l[2], l[1] / l[2]);
        self.casters.iter().any(|c| {
            if c.top <= p[2] + 1e-3 {
                return false;
            }
            let h = c.top - p[2];
            let (dx, dy) = (p[0] + h * sx - c.x, p[1] + h * sy - c.y);
            if c.round {
                dx * dx + dy * dy < c.half * c.half
            } else {
                dx.abs() < c.half && dy.abs() < c.half
            }
        })
    }

    /// Render one camera into RGB + depth.
    pub fn render(&self, cam: &Camera, view: View) -> (RgbImage, DepthImage) {
        let (w, h) = (cam.width, cam.height);
        let n = (w * h) as usize;
        let mut rgb = Vec::with_capacity(n * 3);
        let mut depth = Vec::with_capacity(n);
        // Screen-space bounds per primitive, so each pixel tests only a few.
        let mut active: Vec<(usize, [f32; 4])> = Vec::with_capacity(self.prims.len());
        for (i, p) in self.prims.iter().enumerate() {
            if view == View::Wrist && !p.in_wrist {
                continue;
            }
            let mut r = [f32::MAX, f32::MAX, f32::MIN, f32::MIN];
            let mut behind = false;
            for k in 0..8 {
                let q = [
                    if k & 1 == 0 { p.lo[0] } else { p.hi[0] },
                    if k & 2 == 0 { p.lo[1] } else { p.hi[1] },
                    if k & 4 == 0 { p.lo[2] } else { p.hi[2] },
                ];
                let (u, v, z) = cam.project(q);
                if z < 1e-3 {
                    behind = true;
                    break;
                }
                r = [r[0].min(u), r[1].min(v), r[2].max(u), r[3].max(v)];
            }
            if behind {
                r = [f32::MIN, f32::MIN, f32::MAX, f32::MAX];
            }
            if r[2] < 0.0 || r[3] < 0.0 || r[0] > w as f32 || r[1] > h as f32 {
                continue;
            }
            active.push((i, [r[0] - 1.0, r[1] - 1.0, r[2] + 1.0, r[3] + 1.0]));
        }
        let light = light_dir();
        let o = cam.pos;
        let mut row: Vec<(usize, [f32; 4])> = Vec::with_capacity(active.len());
        for py in 0..h {
            let fy = py as f32 + 0.5;
            row.clear();
            row.extend(active.iter().filter(|(_, r)| fy >= r[1] && fy <= r[3]));
            for px in 0..w {
                let fx = px as f32 + 0.5;
                let d = cam.ray(px, py);
                let mut best_t = FAR;
                let mut col = [0.55, 0.65, 0.8];
                let mut nrm = [0.0, 0.0, 1.0];
                let mut hit_any = false;
                let mut on_table = false;
                // table or ground
                if d[2] < 0.0 {
                    let t = -o[2] / d[2];
                    let (x, y) = (o[0] + t * d[0], o[1] + t * d[1]);
                    if x.abs() <= TABLE_HALF[0] && y.abs() <= TABLE_HALF[1] {
                        let check = ((x * 10.0 + 10.0) as i32 + (y * 10.0 + 10.0) as i32) & 1;
                        col = if check == 0 {
                            [0.80, 0.70, 0.55]
                        } else {
                            [0.74, 0.64, 0.50]
                        };
                        best_t = t;
                        hit_any = true;
                        on_table = true;
                    } else {
                        let t = (GROUND_Z - o[2]) / d[2];
                        col = [0.32, 0.32, 0.34];
                        best_t = t.min(FAR);
                        hit_any = true;
                    }
                }
                for &(i, r) in &row {
                    if fx < r[0] || fx > r[2] {
                        continue;
                    }
                    let p = &self.prims[i];
                    if let Some((t, n)) = p.hit(o, d) {
                        if t < best_t {
                            best_t = t;
                            on_table = false;
                            col = p.color;
                            nrm = n;
                            hit_any = true;
                        }
                    }
                }
                let c = if hit_any {
                    let pt = [
                        o[0] + best_t * d[0],
                        o[1] + best_t * d[1],
                        o[2] + best_t * d[2],
                    ];
                    let lam = dot(nrm, light).max(0.0);
                    let shadowed = if on_table {
                        self.table_in_shadow(pt[0], pt[1])
                    } else {
                        lam > 0.0 && self.in_shadow(pt, light)
                    };
                    let lit = if shadowed { 0.3 } else { 1.0 };
                    shade(col, 0.38 + 0.62 * lam * lit)
                } else {
                    col
                };
                rgb.extend_from_slice(&[
                    (c[0].clamp(0.0, 1.0) * 255.0 + 0.5) as u8,
                    (c[1].clamp(0.0, 1.0) * 255.0 + 0.5) as u8,
                    (c[2].clamp(0.0, 1.0) * 255.0 + 0.5) as u8,
                ]);
                depth.push(if hit_any { best_t } else { FAR });
            }
        }
        (
            RgbImage {
                width: w,
                height: h,
                data: rgb,
            },
            DepthImage {
                width: w,
                height: h,
                data: depth,
            },
        )
    }
}

/// Both cameras' RGB and depth for one world state.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Views {
    pub agent_rgb: RgbImage,
    pub agent_depth: DepthImage,
    pub wrist_rgb: RgbImage,
    pub wrist_depth: DepthImage,
}

/// Renders at a fixed resolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Renderer {
    pub width: u32,
    pub height: u32,
}

impl Default for Renderer {
    fn default() -> Self {
        Self {
            width: DEFAULT_RES,
            height: DEFAULT_RES,
        }
    }
}

impl Renderer {
    /// 8..=1024 pixels a side.
    pub fn new(width: u32, height: u32) -> Result<Self, SimError> {
        if !(8..=1024).contains(&width) || !(8..=1024).contains(&height) {
            return Err(SimError::Resolution { width, height });
        }
        Ok(Self { width, height })
    }

    pub fn render(&self, w: &World, view: View) -> (RgbImage, DepthImage) {
        let scene = Scene::new(w);
        scene.render(&self.camera(w, view), view)
    }

    pub fn camera(&self, w: &World, view: View) -> Camera {
        match view {
            View::Agent => Camera::agent(self.width, self.height),
            View::Wrist => Camera::wrist(w, self.width, self.height),
        }
    }

    pub fn render_views(&self, w: &World) -> Views {
        let scene = Scene::new(w);
        let (agent_rgb, agent_depth) = scene.render(&self.camera(w, View::Agent), View::Agent);
        let (wrist_rgb, wrist_depth) = scene.render(&self.camera(w, View::Wrist), View::Wrist);
        Views {
            agent_rgb,
            agent_depth,
            wrist_rgb,
            wrist_depth,
        }
    }
}
