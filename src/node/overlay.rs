//! `~/cache_overlay`: each step's cache overlay ([`plots::overlay`](crate::plots::overlay)) for a person watching,
//! drawn on a thread of its own once the step's commands are out, and only while someone
//! subscribes (the planner keeps the prepared frames only then).

use std::sync::mpsc::{self, TrySendError};

use anyhow::{Context as _, Result};
use image::RgbImage;
use ros2_client::Publisher;

use crate::msgs::{self, Header};
use crate::plots::overlay::{self, OverlayStep};
use crate::policy::StepReport;

/// The frames the towers saw at a step, kept for its overlay.
#[derive(Debug, Clone)]
pub struct PreparedFrames {
    pub images: Vec<RgbImage>,
    pub patch_size: u32,
}

/// One step's overlay, as the worker hands it over.
pub struct CacheOverlay {
    pub frames: PreparedFrames,
    pub report: StepReport,
    /// The margin the `previous` gate compared with θ_m at this step.
    pub gating_margin: Option<f32>,
    /// The camera frame's header: the overlay is stamped as the frame it shows.
    pub header: Header,
    pub scale: u32,
}

/// The previous step's margin within an episode: what gated the step after it.
#[derive(Default)]
pub struct MarginTrail {
    last: Option<(u64, u64, f32)>,
}

impl MarginTrail {
    /// The margin that gated `report`'s step (None on an episode's first step), remembering
    /// its own for the next.
    pub fn gating(&mut self, report: &StepReport) -> Option<f32> {
        let gating = self
            .last
            .filter(|&(e, s, _)| e == report.episode && s + 1 == report.step)
            .map(|(_, _, m)| m);
        self.last = Some((report.episode, report.step, report.margin));
        gating
    }
}

/// The overlay thread's end: one overlay may wait while another is drawn; one that finds the
/// thread busy is dropped (a viewer wants the latest, and the control path never waits).
pub struct OverlayPublisher {
    jobs: mpsc::SyncSender<CacheOverlay>,
}

impl OverlayPublisher {
    pub fn start(publisher: Publisher<msgs::Image>, topic: String) -> Result<Self> {
        let (jobs, inbox) = mpsc::sync_channel::<CacheOverlay>(1);
        std::thread::Builder::new()
            .name("cache-overlay".into())
            .spawn(move || {
                for job in inbox {
                    if let Err(e) = publish(&publisher, job) {
                        tracing::warn!(topic = %topic, "cannot publish the cache overlay: {e:#}");
                    }
                }
            })
            .context("cannot start the cache overlay thread")?;
        Ok(Self { jobs })
    }

    /// False: the thread was busy and `overlay` is dropped.
    pub fn offer(&self, overlay: CacheOverlay) -> Result<bool, String> {
        match self.jobs.try_send(overlay) {
            Ok(()) => Ok(true),
            Err(TrySendError::Full(_)) => Ok(false),
            Err(TrySendError::Disconnected(_)) => Err("the overlay thread is gone".into()),
        }
    }
}

/// `job` drawn, as sensor_msgs/Image rgb8.
pub fn draw(job: &CacheOverlay) -> Result<msgs::Image> {
    let drawn = overlay::render(
        &OverlayStep {
            frames: &job.frames.images,
            patch_size: job.frames.patch_size,
            report: &job.report,
            gating_margin: job.gating_margin,
        },
        job.scale,
    )?;
    Ok(msgs::Image::rgb8(job.header.clone(), drawn))
}

fn publish(publisher: &Publisher<msgs::Image>, job: CacheOverlay) -> Result<()> {
    let msg = draw(&job)?;
    publisher.publish(msg).map_err(|e| anyhow::anyhow!("{e:?}"))
}
