//! The engine on a thread of its own, so that the worker's control ticks go on streaming
//! the current chunk while the next one is planned (OpenVLA-OFT's chunks executed on time),
//! and so that the robots one process serves share it: the [`Scheduler`] batches their
//! pending steps. Each robot's commands run in the order sent; a step's outcome comes back
//! on the channel its request names, or to the robot worker's inbox
//! ([`Shared::deliver_plan`]).

use std::collections::BTreeMap;
use std::panic::AssertUnwindSafe;
use std::sync::mpsc;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context as _, Result};

use super::overlay::PreparedFrames;
use super::shared::{Fault, PlannedStep, Shared, StepOutcome};
use crate::policy::engine::{step_batch, Observation, StepRequest};
use crate::policy::{CacheConfig, Engine, StepReport};
use crate::runtime::image::EncodedFrame;
use crate::runtime::{self, Admitted, Needs};

/// A frame admitted to a step. The frames come still encoded: decoding a large or
/// compressed frame takes milliseconds, which belong to the planner's thread, not the
/// control clock's.
pub struct EncodedInputs {
    pub camera: Arc<EncodedFrame>,
    /// With OpenVLA-OFT's wrist frame and proprio, paired.
    pub admitted: Admitted<Arc<EncodedFrame>>,
    pub max_pixels: u64,
}

impl EncodedInputs {
    fn decode(&self) -> Result<(image::RgbImage, Admitted<image::RgbImage>), (Fault, String)> {
        let decode = |frame: &EncodedFrame, what: &str| {
            frame
                .decode(self.max_pixels)
                .map_err(|e| (Fault::Rejected, format!("{what} rejected: {e}")))
        };
        let camera = decode(&self.camera, "frame")?;
        let admitted = self
            .admitted
            .clone()
            .try_map_wrist(|wrist| decode(&wrist, "wrist image"))?;
        Ok((camera, admitted))
    }
}

enum Command {
    /// A robot's engine joins the scheduler.
    Join {
        robot: u64,
        engine: Box<Engine>,
        shared: Arc<Shared>,
    },
    Step(Job),
    Reset(u64),
    SetCache(u64, CacheConfig, mpsc::Sender<Result<()>>),
    /// The robot leaves; its engine comes back.
    Leave(u64, mpsc::Sender<Engine>),
}

impl Command {
    fn robot(&self) -> u64 {
        match self {
            Self::Join { robot, .. } | Self::Step(Job { robot, .. }) => *robot,
            Self::Reset(robot) | Self::SetCache(robot, ..) | Self::Leave(robot, _) => *robot,
        }
    }
}

/// The engine thread that the robots of one process share: every robot's engine (its
/// episode, K/V store, gate and knobs) on one thread, their steps batched. Batching policy:
/// when the engine is free it takes every step pending, one per robot, into one batched
/// forward, and waits for no one; a robot's step waits at most for the batch running when
/// it arrived, so none starves. A single robot's steps run one by one, as before.
#[derive(Clone)]
pub struct Scheduler {
    commands: mpsc::Sender<Command>,
    next_robot: Arc<std::sync::atomic::AtomicU64>,
}

impl Scheduler {
    pub fn start() -> Result<Self> {
        let (commands, inbox) = mpsc::channel();
        std::thread::Builder::new()
            .name("planner".into())
            .spawn(move || serve(inbox))
            .context("cannot start the planner thread")?;
        Ok(Self {
            commands,
            next_robot: Arc::default(),
        })
    }

    /// A robot's engine joins; its planner plans its steps.
    pub fn planner(&self, engine: Engine, shared: Arc<Shared>) -> Planner {
        let robot = self
            .next_robot
            .fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        let needs = runtime::needs(&engine);
        let planner = Planner {
            commands: self.commands.clone(),
            robot,
            needs,
            next_id: 0,
        };
        planner.send(Command::Join {
            robot,
            engine: Box::new(engine),
            shared,
        });
        planner
    }
}

/// One robot's way to the scheduler.
pub struct Planner {
    commands: mpsc::Sender<Command>,
    robot: u64,
    /// What the checkpoint takes beside the camera image.
    pub needs: Needs,
    next_id: u64,
}

impl Planner {
    fn send(&self, command: Command) {
        // The thread ends only when every sender is dropped (or it panicked outside a
        // step, which `into_engine` reports).
        let _ = self.commands.send(command);
    }

    /// Plans one step and waits for it.
    pub fn step(&mut self, inputs: EncodedInputs, instruction: String) -> StepOutcome {
        let (reply, outcome) = mpsc::channel();
        self.send_step(inputs, instruction, Some(reply));
        outcome
            .recv()
            .unwrap_or_else(|_| Err((Fault::Failed, "the planner thread is gone".into())))
    }

    /// Starts planning one step; its outcome reaches the worker's inbox under the id
    /// returned.
    pub fn dispatch(&mut self, inputs: EncodedInputs, instruction: String) -> u64 {
        self.send_step(inputs, instruction, None)
    }

    /// The step under a new id; `reply`: where its outcome goes (`None`: the inbox).
    fn send_step(
        &mut self,
        inputs: EncodedInputs,
        instruction: String,
        reply: Option<mpsc::Sender<StepOutcome>>,
    ) -> u64 {
        self.next_id += 1;
        self.send(Command::Step(Job {
            robot: self.robot,
            id: self.next_id,
            inputs,
            instruction,
            reply,
            sent: Instant::now(),
        }));
        self.next_id
    }

    pub fn reset(&self) {
        self.send(Command::Reset(self.robot));
    }

    pub fn set_cache_config(&self, config: CacheConfig) -> Result<()> {
        let (reply, done) = mpsc::channel();
        self.send(Command::SetCache(self.robot, config, reply));
        done.recv().context("the planner thread is gone")?
    }

    /// Leaves the scheduler and takes the engine back.
    pub fn into_engine(self) -> Engine {
        let (reply, engine) = mpsc::channel();
        self.send(Command::Leave(self.robot, reply));
        engine
            .recv()
            .unwrap_or_else(|_| panic!("the planner thread panicked outside a step"))
    }
}

/// A robot the scheduler serves.
struct Robot {
    engine: Box<Engine>,
    shared: Arc<Shared>,
}

impl Robot {
    /// The frames its last step saw, while someone watches its overlay (a copy of one
    /// tower-sized frame per camera: microseconds).
    fn overlay_frames(&self) -> Option<PreparedFrames> {
        if !self
            .shared
            .overlay_wanted
            .load(std::sync::atomic::Ordering::Relaxed)
        {
            return None;
        }
        Some(PreparedFrames {
            images: self.engine.prepared_frames()?.to_vec(),
            patch_size: self.engine.model().patch_size() as u32,
        })
    }
}

/// A robot's step, sent and waiting for the next batch.
struct Job {
    robot: u64,
    id: u64,
    inputs: EncodedInputs,
    instruction: String,
    /// `None`: deliver to the robot worker's inbox.
    reply: Option<mpsc::Sender<StepOutcome>>,
    sent: Instant,
}

fn serve(inbox: mpsc::Receiver<Command>) {
    let mut robots: BTreeMap<u64, Robot> = BTreeMap::new();
    while let Ok(first) = inbox.recv() {
        let mut pending: Vec<Job> = Vec::new();
        for command in std::iter::once(first).chain(inbox.try_iter()) {
            // Commands keep their order per robot: one that follows a pending step (or a
            // second step) waits for the batch to run.
            if pending.iter().any(|j| j.robot == command.robot()) {
                run_batch(&mut robots, std::mem::take(&mut pending));
            }
            match command {
                Command::Join {
                    robot,
                    engine,
                    shared,
                } => {
                    robots.insert(robot, Robot { engine, shared });
                }
                Command::Step(job) => pending.push(job),
                Command::Reset(robot) => {
                    if let Some(r) = robots.get_mut(&robot) {
                        r.engine.reset();
                    }
                }
                Command::SetCache(robot, config, reply) => {
                    let result = match robots.get_mut(&robot) {
                        Some(r) => r.engine.set_cache_config(config),
                        None => Err(anyhow::anyhow!("robot {robot} has no engine")),
                    };
                    let _ = reply.send(result);
                }
                Command::Leave(robot, reply) => {
                    if let Some(r) = robots.remove(&robot) {
                        let _ = reply.send(*r.engine);
                    }
                }
            }
        }
        run_batch(&mut robots, pending);
    }
}

/// One batched step for every pending job (one per robot), robots on different models in
/// batches of their own; each outcome to its robot.
fn run_batch(robots: &mut BTreeMap<u64, Robot>, jobs: Vec<Job>) {
    let started = Instant::now();
    let mut decoded = Vec::new();
    for job in jobs {
        match job.inputs.decode() {
            Ok(frames) => decoded.push((job, frames)),
            Err(refused) => deliver(robots, job, Err(refused)),
        }
    }
    let mut by_model: Vec<Vec<(Job, Frames)>> = Vec::new();
    for (job, frames) in decoded {
        let Some(model) = robots.get(&job.robot).map(|r| r.engine.shared_model()) else {
            deliver(robots, job, Err((Fault::Failed, "no engine".into())));
            continue;
        };
        let same = by_model.iter_mut().find(|group| {
            robots
                .get(&group[0].0.robot)
                .is_some_and(|r| Arc::ptr_eq(&r.engine.shared_model(), &model))
        });
        match same {
            Some(group) => group.push((job, frames)),
            None => by_model.push(vec![(job, frames)]),
        }
    }
    for group in by_model {
        let (jobs, frames): (Vec<Job>, Vec<Frames>) = group.into_iter().unzip();
        let outcomes = step_group(robots, &jobs, frames);
        for (job, outcome) in jobs.into_iter().zip(outcomes) {
            let outcome = outcome.map(|mut report| {
                report.latency_ms.queue = (started - job.sent).as_secs_f64() * 1e3;
                let frames = robots.get(&job.robot).and_then(Robot::overlay_frames);
                PlannedStep { report, frames }
            });
            deliver(robots, job, outcome);
        }
    }
}

type Frames = (image::RgbImage, Admitted<image::RgbImage>);

/// The engine on one batch of robots sharing a model. A panic inside it must not end the
/// node: it becomes each robot's fault, and their episodes restart cold rather than trust
/// state left half-written.
fn step_group(
    robots: &mut BTreeMap<u64, Robot>,
    jobs: &[Job],
    frames: Vec<Frames>,
) -> Vec<Result<StepReport, (Fault, String)>> {
    let observations: Vec<(Vec<image::RgbImage>, Option<Vec<f64>>)> = frames
        .into_iter()
        .map(|(camera, admitted)| admitted.into_observation(camera))
        .collect();
    let ids: Vec<u64> = jobs.iter().map(|job| job.robot).collect();
    let step = std::panic::catch_unwind(AssertUnwindSafe(|| {
        let mut engines: BTreeMap<u64, &mut Engine> = robots
            .iter_mut()
            .filter(|(id, _)| ids.contains(id))
            .map(|(id, r)| (*id, &mut *r.engine))
            .collect();
        let mut batch: Vec<(&mut Engine, StepRequest)> = jobs
            .iter()
            .zip(&observations)
            .map(|(job, (images, proprio))| {
                let engine = engines.remove(&job.robot).expect("one job per robot");
                let observation = Observation {
                    images,
                    proprio: proprio.as_deref(),
                };
                let request = StepRequest {
                    observation,
                    instruction: &job.instruction,
                };
                (engine, request)
            })
            .collect();
        step_batch(&mut batch)
    }));
    match step {
        Ok(reports) => reports
            .into_iter()
            .map(|r| r.map_err(|e| (Fault::Failed, format!("inference failed: {e:#}"))))
            .collect(),
        Err(panic) => {
            for id in &ids {
                if let Some(r) = robots.get_mut(id) {
                    r.engine.reset();
                }
            }
            let what = panic
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| panic.downcast_ref::<&str>().copied())
                .unwrap_or("unknown panic");
            ids.iter()
                .map(|_| {
                    Err((
                        Fault::Failed,
                        format!("inference panicked: {what}; episode reset"),
                    ))
                })
                .collect()
        }
    }
}

/// A step's outcome to its robot: to the waiting caller, or to its worker's inbox.
fn deliver(robots: &BTreeMap<u64, Robot>, job: Job, outcome: StepOutcome) {
    match job.reply {
        Some(reply) => {
            let _ = reply.send(outcome);
        }
        None => {
            if let Some(r) = robots.get(&job.robot) {
                r.shared.deliver_plan(job.id, outcome);
            }
        }
    }
}
