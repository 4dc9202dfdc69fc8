//! One control step, the same for every front end: the frame's freshness, its companions
//! (OpenVLA-OFT's wrist frame and proprio), the engine step, the action guard and the step
//! record, in that order. Replay, the simulator and `gvla predict` take it at once
//! ([`StepController::step`]); the node runs the engine on its planner thread while its
//! control clock streams the current chunk, so it takes the same phases one by one
//! ([`StepController::admit`], the engine step on [`Admitted::into_observation`], batched
//! with other robots', [`StepController::judge`]).

use anyhow::Result;
use image::RgbImage;
use thiserror::Error;

use super::companions::{CompanionError, Companions, Needs};
use super::guard::{ActionGuard, Clock, GuardConfig, Refusal};
use super::record::{FrameStamp, StepRecord};
use crate::policy::engine::Observation;
use crate::policy::{Engine, Latency, StepReport};

/// When a frame's age is read.
#[derive(Debug, Clone)]
pub enum StepClock {
    /// By the clock that stamps the frames, when each phase runs (the node, the simulator).
    Live(Clock),
    /// A recorded frame: at its receive time before the step, and at that time plus the
    /// step's latency after it, when the node would have finished it (replay).
    Replayed { received_ns: i64 },
}

impl StepClock {
    fn before_step(&self) -> Clock {
        match self {
            Self::Live(clock) => clock.clone(),
            Self::Replayed { received_ns } => Clock::At(*received_ns),
        }
    }

    fn after_step(&self, latency: &Latency) -> Clock {
        match self {
            Self::Live(clock) => clock.clone(),
            Self::Replayed { received_ns } => Clock::At(received_ns + (latency.total * 1e6) as i64),
        }
    }
}

/// Why a frame gets no step: nothing is spent on it, and the engine's state stays as it was.
#[derive(Debug, Clone, Error, PartialEq)]
pub enum Skipped {
    /// Older than `stale_image_timeout` already when it came to be stepped.
    #[error(transparent)]
    Stale(Refusal),
    /// A companion the checkpoint takes is missing or out of sync.
    #[error(transparent)]
    Incomplete(CompanionError),
}

#[derive(Debug, Error)]
pub enum StepError {
    #[error(transparent)]
    Skipped(Skipped),
    /// The engine refused or failed the step.
    #[error("{0:#}")]
    Failed(anyhow::Error),
}

/// A frame admitted to a step, with the companions paired to it (`W`: a wrist frame,
/// decoded or still encoded).
#[derive(Debug, Clone)]
pub struct Admitted<W> {
    pub source: FrameStamp,
    pub wrist: Option<W>,
    pub proprio: Option<Vec<f64>>,
}

impl<W> Admitted<W> {
    /// The same admission with its wrist frame decoded.
    pub fn try_map_wrist<V, E>(
        self,
        decode: impl FnOnce(W) -> Result<V, E>,
    ) -> Result<Admitted<V>, E> {
        Ok(Admitted {
            source: self.source,
            wrist: self.wrist.map(decode).transpose()?,
            proprio: self.proprio,
        })
    }
}

impl Admitted<RgbImage> {
    /// The engine step on the camera frame and its companions.
    pub fn run(self, engine: &mut Engine, camera: RgbImage, instruction: &str) -> Result<Stepped> {
        let source = self.source.clone();
        let (images, proprio) = self.into_observation(camera);
        let observation = Observation {
            images: &images,
            proprio: proprio.as_deref(),
        };
        let report = engine.step_observation(&observation, instruction)?;
        Ok(Stepped { source, report })
    }

    /// The engine's images (the camera, then the wrist frame) and proprio.
    pub fn into_observation(self, camera: RgbImage) -> (Vec<RgbImage>, Option<Vec<f64>>) {
        let mut images = vec![camera];
        images.extend(self.wrist);
        (images, self.proprio)
    }
}

/// An engine step, still to go through the guard.
#[derive(Debug, Clone)]
pub struct Stepped {
    pub source: FrameStamp,
    pub report: StepReport,
}

/// A whole step's inputs.
pub struct StepInput<'a> {
    pub source: FrameStamp,
    pub camera: RgbImage,
    pub companions: &'a Companions<RgbImage>,
    pub instruction: &'a str,
    /// The end effector's position when the step is planned (a workspace box needs it).
    pub ee_position: Option<[f64; 3]>,
}

/// The rules of a step: what the checkpoint takes, how companions pair, the guard.
#[derive(Debug, Clone)]
pub struct StepController {
    pub guard: ActionGuard,
    needs: Needs,
    max_sync_skew: f64,
}

impl StepController {
    pub fn new(needs: Needs, guard: GuardConfig, max_sync_skew: f64) -> Self {
        Self {
            guard: ActionGuard::new(guard),
            needs,
            max_sync_skew,
        }
    }

    /// The controller for `engine`'s checkpoint.
    pub fn for_engine(engine: &Engine, guard: GuardConfig, max_sync_skew: f64) -> Self {
        Self::new(super::needs(engine), guard, max_sync_skew)
    }

    /// Freshness, then the companions: what the step takes, or why the frame gets none.
    pub fn admit<W: Clone>(
        &self,
        source: FrameStamp,
        companions: &Companions<W>,
        clock: &StepClock,
    ) -> Result<Admitted<W>, Skipped> {
        self.guard
            .check_fresh(source.stamp_ns, &clock.before_step())
            .map_err(Skipped::Stale)?;
        let paired = companions
            .for_frame(self.needs, source.stamp_ns, self.max_sync_skew)
            .map_err(Skipped::Incomplete)?;
        Ok(Admitted {
            wrist: paired.wrist.cloned(),
            proprio: paired.proprio.map(<[f64]>::to_vec),
            source,
        })
    }

    /// The guard on the step's chunk, judged when the step ends, and the record of it all.
    pub fn judge(
        &self,
        stepped: Stepped,
        clock: &StepClock,
        ee_position: Option<[f64; 3]>,
    ) -> StepRecord {
        let at = clock.after_step(&stepped.report.latency_ms);
        let guarded = self
            .guard
            .check(&stepped.report, stepped.source.stamp_ns, &at, ee_position);
        StepRecord::new(stepped.source, stepped.report, guarded)
    }

    /// The whole step on one thread.
    pub fn step(
        &self,
        engine: &mut Engine,
        input: StepInput<'_>,
        clock: &StepClock,
    ) -> Result<StepRecord, StepError> {
        let admitted = self
            .admit(input.source, input.companions, clock)
            .map_err(StepError::Skipped)?;
        let stepped = admitted
            .run(engine, input.camera, input.instruction)
            .map_err(StepError::Failed)?;
        Ok(self.judge(stepped, clock, input.ee_position))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::Stamped;

    const SECOND: i64 = 1_000_000_000;

    fn controller(stale_timeout: f64, needs: Needs) -> StepController {
        let guard = GuardConfig {
            action_dim: 7,
            stale_timeout,
            ..GuardConfig::default()
        };
        StepController::new(needs, guard, 0.05)
    }

    fn at(stamp_ns: i64) -> FrameStamp {
        FrameStamp {
            stamp_ns,
            frame_id: "camera".into(),
        }
    }

    #[test]
    fn a_frame_stale_on_arrival_is_skipped_before_its_companions_are_asked() {
        let wrist_needed = Needs {
            wrist: true,
            proprio: false,
        };
        let none = Companions::<u8>::default();
        let replayed = StepClock::Replayed {
            received_ns: 10 * SECOND,
        };
        let skipped = controller(0.5, wrist_needed)
            .admit(at(9 * SECOND), &none, &replayed)
            .unwrap_err();
        assert!(matches!(skipped, Skipped::Stale(Refusal::Stale { .. })));
        let fresh = controller(0.5, wrist_needed)
            .admit(at(10 * SECOND), &none, &replayed)
            .unwrap_err();
        assert_eq!(
            fresh,
            Skipped::Incomplete(CompanionError::Missing("wrist image"))
        );
    }

    #[test]
    fn admission_pairs_the_companions_the_checkpoint_takes() {
        let companions = Companions {
            wrist: Some(Stamped {
                stamp_ns: SECOND,
                value: 7u8,
            }),
            proprio: Some(Stamped {
                stamp_ns: SECOND,
                value: std::sync::Arc::from(vec![0.5; 8]),
            }),
        };
        let both = Needs {
            wrist: true,
            proprio: true,
        };
        let admitted = controller(0.0, both)
            .admit(at(SECOND), &companions, &StepClock::Live(Clock::System))
            .unwrap();
        assert_eq!(admitted.wrist, Some(7));
        assert_eq!(admitted.proprio.as_deref(), Some(&[0.5; 8][..]));
        let camera_only = controller(0.0, Needs::default())
            .admit(at(SECOND), &companions, &StepClock::Live(Clock::System))
            .unwrap();
        assert_eq!((camera_only.wrist, camera_only.proprio), (None, None));
    }

    #[test]
    fn a_replayed_step_is_judged_when_the_node_would_have_finished_it() {
        let report = StepReport {
            action_chunk: vec![vec![0.0; 7]],
            latency_ms: Latency {
                total: 400.0,
                ..Latency::default()
            },
            ..StepReport::default()
        };
        let stepped = Stepped {
            source: at(0),
            report,
        };
        let clock = StepClock::Replayed {
            received_ns: SECOND / 5,
        };
        // Received at 0.2 s, done at 0.6 s: past a 0.5 s timeout only once the step ran.
        let record = controller(0.5, Needs::default()).judge(stepped, &clock, None);
        assert!(matches!(record.refusal, Some(Refusal::Stale { .. })));
        assert!(record.refusal.unwrap().to_string().contains("0.600 s old"));
    }
}
