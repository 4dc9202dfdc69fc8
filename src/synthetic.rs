//! A deterministic synthetic tabletop episode: a static textured table, a gripper that sweeps
//! over it and a block it pushes, with faint sensor noise (so frames are never bit-identical).

use image::{Rgb, RgbImage};

/// A small deterministic PRNG (SplitMix64), so frames are the same on every machine.
#[derive(Debug, Clone)]
pub struct SplitMix(u64);

impl SplitMix {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f32 {
        let u1 = self.uniform().max(1e-7);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f32::consts::PI * u2).cos()
    }
}

pub struct SyntheticEpisode {
    pub width: u32,
    pub height: u32,
    pub frames: usize,
    seed: u64,
    table: RgbImage,
}

impl SyntheticEpisode {
    pub fn new(width: u32, height: u32, frames: usize, seed: u64) -> Self {
        let mut rng = SplitMix::new(seed);
        let phase = rng.uniform() * 6.0;
        let table = RgbImage::from_fn(width, height, |x, y| {
            let (fx, fy) = (x as f32 / width as f32, y as f32 / height as f32);
            let grain = ((fx * 37.0 + phase).sin() * (fy * 23.0).cos() * 18.0) as i32;
            let tile = if (x / 28 + y / 28) % 2 == 0 { 12 } else { -12 };
            let base = [150 + grain + tile, 110 + grain / 2 + tile, 80 + tile];
            Rgb(base.map(|v| v.clamp(0, 255) as u8))
        });
        Self {
            width,
            height,
            frames,
            seed,
            table,
        }
    }

    /// Frame `t`: the arm reaches for the block, then carries it; a ball rolls around.
    pub fn frame(&self, t: usize) -> RgbImage {
        let mut img = self.table.clone();
        let progress = t as f32 / self.frames.max(1) as f32;
        // The arm sweeps out and back three times per episode.
        let sweep = 1.0 - (2.0 * (3.0 * progress).fract() - 1.0).abs();
        let (w, h) = (self.width as f32, self.height as f32);
        let grip = (w * (0.15 + 0.6 * sweep), h * (0.25 + 0.35 * sweep));
        let block = if progress < 0.5 {
            (w * 0.5, h * 0.55)
        } else {
            (grip.0, grip.1 + h * 0.1)
        };
        let angle = 3.0 * progress * std::f32::consts::TAU;
        let ball = (
            w * (0.72 + 0.15 * angle.cos()),
            h * (0.72 + 0.15 * angle.sin()),
        );
        fill_rect(&mut img, block, (w * 0.16, h * 0.16), [200, 30, 30], true);
        fill_rect(&mut img, ball, (w * 0.2, h * 0.26), [40, 160, 60], true);
        // The arm is striped, so every patch it covers changes as it moves.
        fill_rect(
            &mut img,
            (grip.0, grip.1 / 2.0),
            (w * 0.24, grip.1),
            [90, 90, 100],
            true,
        );
        fill_rect(&mut img, grip, (w * 0.2, h * 0.06), [40, 40, 50], false);
        let mut rng = SplitMix::new(self.seed ^ (t as u64).wrapping_mul(0x2545_F491_4F6C_DD1D));
        for px in img.pixels_mut() {
            let noise = (rng.normal() * 0.6).round() as i32;
            for c in px.0.iter_mut() {
                *c = (*c as i32 + noise).clamp(0, 255) as u8;
            }
        }
        img
    }
}

fn fill_rect(
    img: &mut RgbImage,
    center: (f32, f32),
    size: (f32, f32),
    color: [u8; 3],
    striped: bool,
) {
    let x0 = (center.0 - size.0 / 2.0).max(0.0) as u32;
    let y0 = (center.1 - size.1 / 2.0).max(0.0) as u32;
    let x1 = ((center.0 + size.0 / 2.0) as u32).min(img.width());
    let y1 = ((center.1 + size.1 / 2.0) as u32).min(img.height());
    for y in y0..y1 {
        for x in x0..x1 {
            let shade = if striped && (((x - x0) + y) / 6).is_multiple_of(2) {
                50
            } else {
                0
            };
            img.put_pixel(x, y, Rgb(color.map(|c| c.saturating_add(shade))));
        }
    }
}
