//! The camera: a fixed oblique pinhole view of the table, rasterised with filled convex
//! polygons and flat face shading. The gripper's height shows twice: it rises in the image
//! and leaves its shadow behind on the surface below it.

use image::{Rgb, RgbImage};

use super::scene::{Distractor, ReadyLight, Scene, Shape, BOWL_RIM, PLATE_TOP};
use crate::synthetic::SplitMix;

/// The camera renders what the policy takes.
pub const SIZE: u32 = crate::model::config::OPENVLA_IMAGE_SIZE as u32;

const EYE: [f32; 3] = [0.0, -0.4, 0.62];
const LOOK_AT: [f32; 3] = [0.0, 0.02, 0.0];
/// Focal length in pixels: the workspace fills most of the frame.
const FOCAL: f32 = 340.0;
/// Standard deviation of the per-pixel sensor noise, in 8-bit levels.
const NOISE: f32 = 2.0;
/// The ready light, flush with the table at the far right (image space: centre and radius
/// in pixels, inside one 28-pixel patch of the grid's second row): a frosted white lens
/// unlit, green lit. VLA-Cache's layer schedule drops the reusable patches in ascending
/// order, so the top rows are reused first; a lamp at the near right (row 7) never was.
const LAMP_CENTRE: Point = (210.0, 42.0);
const LAMP_RADIUS: f32 = 9.0;
const LAMP_OFF: [f32; 3] = [225.0, 225.0, 222.0];
const LAMP_ON: [f32; 3] = [115.0, 255.0, 125.0];

type Point = (f32, f32);

struct Camera {
    right: [f32; 3],
    up: [f32; 3],
    forward: [f32; 3],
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

fn normalize(a: [f32; 3]) -> [f32; 3] {
    let n = dot(a, a).sqrt();
    [a[0] / n, a[1] / n, a[2] / n]
}

impl Camera {
    fn new() -> Self {
        let forward = normalize(sub(LOOK_AT, EYE));
        let right = normalize(cross(forward, [0.0, 0.0, 1.0]));
        let up = cross(right, forward);
        Self { right, up, forward }
    }

    fn project(&self, p: [f32; 3]) -> Point {
        let d = sub(p, EYE);
        let z = dot(d, self.forward).max(1e-3);
        let c = SIZE as f32 / 2.0;
        (
            c + FOCAL * dot(d, self.right) / z,
            c - FOCAL * dot(d, self.up) / z,
        )
    }

    /// Where the ray through pixel (u, v) meets the table plane z = 0.
    fn table_point(&self, u: f32, v: f32) -> Option<(f32, f32)> {
        let c = SIZE as f32 / 2.0;
        let (a, b) = ((u - c) / FOCAL, (c - v) / FOCAL);
        let dir: Vec<f32> = (0..3)
            .map(|i| self.forward[i] + a * self.right[i] + b * self.up[i])
            .collect();
        (dir[2] < 0.0).then(|| {
            let t = -EYE[2] / dir[2];
            (EYE[0] + t * dir[0], EYE[1] + t * dir[1])
        })
    }
}

/// Renders a scene's frames: the static table and lighting are computed once per episode;
/// each frame gets fresh sensor noise.
pub struct Renderer {
    camera: Camera,
    background: RgbImage,
    /// Per-pixel, per-channel light gain (episode lighting: gain, tint, a gradient).
    light: Vec<[f32; 3]>,
    noise: SplitMix,
}

impl Renderer {
    pub fn new(scene: &Scene, seed: u64) -> Self {
        let camera = Camera::new();
        let mut rng = SplitMix::new(seed ^ 0x7AB1_E000);
        let wood = [
            150.0 + 30.0 * rng.uniform(),
            110.0 + 20.0 * rng.uniform(),
            75.0 + 20.0 * rng.uniform(),
        ];
        let phase = 6.0 * rng.uniform();
        let background = RgbImage::from_fn(SIZE, SIZE, |u, v| {
            let rgb = match camera.table_point(u as f32 + 0.5, v as f32 + 0.5) {
                Some((x, y)) if y < 0.32 && x.abs() < 0.4 => {
                    let grain = 0.02 * ((x * 90.0 + phase).sin() + (y * 37.0 + x * 8.0).sin());
                    let board = if ((x + 0.4) / 0.12) as i32 % 2 == 0 {
                        1.0
                    } else {
                        0.97
                    };
                    wood.map(|c| c * board * (1.0 + grain))
                }
                _ => [185.0, 190.0, 195.0],
            };
            Rgb(rgb.map(|c| c.clamp(0.0, 255.0) as u8))
        });
        let c = SIZE as f32 / 2.0;
        let light = (0..SIZE * SIZE)
            .map(|i| {
                let (u, v) = ((i % SIZE) as f32 - c, (i / SIZE) as f32 - c);
                let gradient = 1.0 + 0.15 * (scene.light_dir[0] * u + scene.light_dir[1] * v) / c;
                scene.light_tint.map(|t| t * scene.light_gain * gradient)
            })
            .collect();
        Self {
            camera,
            background,
            light,
            noise: SplitMix::new(seed ^ 0x0153_0000),
        }
    }

    pub fn render(&mut self, scene: &Scene) -> RgbImage {
        let mut img = self.background.clone();
        let mut canvas = Canvas {
            img: &mut img,
            camera: &self.camera,
        };
        canvas.draw(scene);
        for (px, light) in img.pixels_mut().zip(&self.light) {
            let bits = self.noise.next_u64();
            for (ch, c) in px.0.iter_mut().enumerate() {
                let a = (bits >> (16 * ch)) & 0xFF;
                let b = (bits >> (16 * ch + 8)) & 0xFF;
                // Triangular noise, standard deviation about NOISE.
                let noise = (a as f32 + b as f32 - 255.0) / 255.0 * NOISE * 2.45;
                *c = (*c as f32 * light[ch] + noise).round().clamp(0.0, 255.0) as u8;
            }
        }
        img
    }
}

struct Canvas<'a> {
    img: &'a mut RgbImage,
    camera: &'a Camera,
}

/// What stands on the table, drawn far to near.
enum Standing {
    Bowl,
    Block(usize),
    Can(usize),
}

impl Canvas<'_> {
    fn draw(&mut self, scene: &Scene) {
        for d in &scene.distractors {
            if let Distractor::Mat { x, y, half, rgb } = *d {
                let corners = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
                    .map(|(sx, sy)| self.at([x + sx * half[0], y + sy * half[1], 0.001]));
                self.fill(&corners, rgb, 1.0);
            }
        }
        let plate = scene.plate;
        let rim = self.circle([plate.x, plate.y, PLATE_TOP], plate.radius);
        self.fill(&rim, [205.0, 205.0, 210.0], 1.0);
        let inner = self.circle([plate.x, plate.y, PLATE_TOP], 0.72 * plate.radius);
        self.fill(&inner, [240.0, 240.0, 245.0], 1.0);

        if let Some(light) = scene.ready_light {
            self.ready_light(&light, scene.steps);
        }

        let g = &scene.gripper;
        let under = scene.support_height(g.pos[0], g.pos[1]);
        let lift = (g.pos[2] - under).max(0.0);
        let shadow = self.circle([g.pos[0], g.pos[1], under + 0.002], 0.016 + 0.06 * lift);
        self.fill(&shadow, [0.0, 0.0, 0.0], (0.5 - 1.5 * lift).max(0.2));

        let mut standing: Vec<(f32, Standing)> = vec![(scene.bowl.y, Standing::Bowl)];
        for (i, b) in scene.blocks.iter().enumerate() {
            if scene.held(i) {
                continue;
            }
            // Blocks in the bowl are drawn over it.
            let key = if scene.bowl.contains(b.pos[0], b.pos[1], 0.0) {
                scene.bowl.y - 1e-3
            } else {
                b.pos[1]
            };
            standing.push((key, Standing::Block(i)));
        }
        for (i, d) in scene.distractors.iter().enumerate() {
            if let Distractor::Can { y, .. } = d {
                standing.push((*y, Standing::Can(i)));
            }
        }
        standing.sort_by(|a, b| b.0.total_cmp(&a.0));
        for (_, item) in standing {
            match item {
                Standing::Bowl => self.bowl(scene),
                Standing::Block(i) => self.block(scene, i),
                Standing::Can(i) => {
                    if let Distractor::Can {
                        x,
                        y,
                        radius,
                        height,
                        rgb,
                    } = scene.distractors[i]
                    {
                        self.cylinder([x, y, 0.0], radius, height, rgb);
                    }
                }
            }
        }
        if let Some(i) = g.holding {
            self.block(scene, i);
        }
        self.gripper(scene);
    }

    fn at(&self, p: [f32; 3]) -> Point {
        self.camera.project(p)
    }

    fn circle(&self, c: [f32; 3], r: f32) -> Vec<Point> {
        (0..24)
            .map(|k| {
                let a = k as f32 / 24.0 * std::f32::consts::TAU;
                self.at([c[0] + r * a.cos(), c[1] + r * a.sin(), c[2]])
            })
            .collect()
    }

    /// The lamp in its grey housing, drawn in image space; its lens fades from frosted white
    /// to green.
    fn ready_light(&mut self, light: &ReadyLight, steps: usize) {
        let disc = |r: f32| -> Vec<Point> {
            (0..24)
                .map(|k| {
                    let a = k as f32 / 24.0 * std::f32::consts::TAU;
                    (LAMP_CENTRE.0 + r * a.cos(), LAMP_CENTRE.1 + r * a.sin())
                })
                .collect()
        };
        self.fill(&disc(1.3 * LAMP_RADIUS), [172.0, 174.0, 180.0], 1.0);
        let level = light.level(steps);
        let rgb = std::array::from_fn(|c| LAMP_OFF[c] + level * (LAMP_ON[c] - LAMP_OFF[c]));
        self.fill(&disc(LAMP_RADIUS), rgb, 1.0);
    }

    fn bowl(&mut self, scene: &Scene) {
        let b = scene.bowl;
        let mut wall = self.circle([b.x, b.y, 0.0], 0.7 * b.radius);
        wall.extend(self.circle([b.x, b.y, BOWL_RIM], b.radius));
        self.fill(&hull(wall), [150.0, 90.0, 50.0], 1.0);
        let rim = self.circle([b.x, b.y, BOWL_RIM], b.radius);
        self.fill(&rim, [185.0, 120.0, 70.0], 1.0);
        let inside = self.circle([b.x, b.y, BOWL_RIM], 0.85 * b.radius);
        self.fill(&inside, [110.0, 62.0, 35.0], 1.0);
    }

    fn block(&mut self, scene: &Scene, i: usize) {
        let b = &scene.blocks[i];
        let rgb = b.color.rgb();
        let (w, h) = (b.shape.width(), b.shape.height());
        match b.shape {
            Shape::Cube => self.cuboid(b.pos, [0.5 * w, 0.5 * w], h, rgb),
            Shape::Disc => self.cylinder(b.pos, 0.5 * w, h, rgb),
        }
    }

    fn cylinder(&mut self, base: [f32; 3], r: f32, h: f32, rgb: [f32; 3]) {
        let top = [base[0], base[1], base[2] + h];
        let mut body = self.circle(base, r);
        body.extend(self.circle(top, r));
        self.fill(&hull(body), rgb.map(|c| c * 0.68), 1.0);
        let lid = self.circle(top, r);
        self.fill(&lid, rgb, 1.0);
    }

    /// A box standing at `base` (centre of its bottom face); top and front faces lit more.
    fn cuboid(&mut self, base: [f32; 3], half: [f32; 2], h: f32, rgb: [f32; 3]) {
        let camera = self.camera;
        let corner = |sx: f32, sy: f32, z: f32| {
            camera.project([base[0] + sx * half[0], base[1] + sy * half[1], base[2] + z])
        };
        let mut all = Vec::new();
        for z in [0.0, h] {
            for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                all.push(corner(sx, sy, z));
            }
        }
        self.fill(&hull(all), rgb.map(|c| c * 0.55), 1.0);
        let front = [
            corner(-1.0, -1.0, 0.0),
            corner(1.0, -1.0, 0.0),
            corner(1.0, -1.0, h),
            corner(-1.0, -1.0, h),
        ];
        self.fill(&front, rgb.map(|c| c * 0.78), 1.0);
        let top = [
            corner(-1.0, -1.0, h),
            corner(1.0, -1.0, h),
            corner(1.0, 1.0, h),
            corner(-1.0, 1.0, h),
        ];
        self.fill(&top, rgb, 1.0);
    }

    fn gripper(&mut self, scene: &Scene) {
        let g = &scene.gripper;
        let [x, y, z] = g.pos;
        let spread = match g.holding {
            Some(i) => 0.5 * scene.blocks[i].shape.width() + 0.006,
            None if g.closed => 0.008,
            None => 0.035,
        };
        let metal = [120.0, 125.0, 135.0];
        self.cuboid([x, y, z + 0.045], [0.014, 0.014], 0.5, [70.0, 72.0, 80.0]);
        self.cuboid(
            [x, y, z + 0.03],
            [spread + 0.012, 0.016],
            0.018,
            [200.0, 120.0, 30.0],
        );
        // The status light on the wrist, as on industrial grippers: green open, red closed.
        let status = if g.closed {
            [230.0, 30.0, 30.0]
        } else {
            [40.0, 210.0, 60.0]
        };
        self.cuboid([x, y, z + 0.048], [0.012, 0.012], 0.012, status);
        for side in [-1.0, 1.0] {
            self.cuboid(
                [x + side * spread, y, z - 0.01],
                [0.007, 0.014],
                0.042,
                metal,
            );
        }
    }

    /// Fills a convex polygon, blending with `alpha`.
    fn fill(&mut self, pts: &[Point], rgb: [f32; 3], alpha: f32) {
        if pts.len() < 3 {
            return;
        }
        let (w, h) = (self.img.width() as i32, self.img.height() as i32);
        let y0 = pts.iter().map(|p| p.1).fold(f32::MAX, f32::min).floor() as i32;
        let y1 = pts.iter().map(|p| p.1).fold(f32::MIN, f32::max).ceil() as i32;
        for py in y0.max(0)..y1.min(h) {
            let yc = py as f32 + 0.5;
            let (mut lo, mut hi) = (f32::MAX, f32::MIN);
            for k in 0..pts.len() {
                let (a, b) = (pts[k], pts[(k + 1) % pts.len()]);
                if (a.1 <= yc) != (b.1 <= yc) {
                    let x = a.0 + (yc - a.1) / (b.1 - a.1) * (b.0 - a.0);
                    lo = lo.min(x);
                    hi = hi.max(x);
                }
            }
            if lo > hi {
                continue;
            }
            let xa = (lo - 0.5).ceil().max(0.0) as i32;
            let xb = ((hi - 0.5).floor() as i32).min(w - 1);
            for px in xa..=xb {
                let p = self.img.get_pixel_mut(px as u32, py as u32);
                for (c, &target) in p.0.iter_mut().zip(&rgb) {
                    let v = *c as f32 * (1.0 - alpha) + target * alpha;
                    *c = v.clamp(0.0, 255.0) as u8;
                }
            }
        }
    }
}

/// Convex hull (monotone chain), counter-clockwise.
fn hull(mut pts: Vec<Point>) -> Vec<Point> {
    pts.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    let turn = |o: Point, a: Point, b: Point| (a.0 - o.0) * (b.1 - o.1) - (a.1 - o.1) * (b.0 - o.0);
    let mut out: Vec<Point> = Vec::with_capacity(pts.len() * 2);
    for pass in 0..2 {
        let start = out.len();
        let ordered: Box<dyn Iterator<Item = &Point>> = if pass == 0 {
            Box::new(pts.iter())
        } else {
            Box::new(pts.iter().rev())
        };
        for &p in ordered {
            while out.len() >= start + 2 && turn(out[out.len() - 2], out[out.len() - 1], p) <= 0.0 {
                out.pop();
            }
            out.push(p);
        }
        out.pop();
    }
    out
}
