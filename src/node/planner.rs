//! The engine on a thread of its own, so that the worker's control ticks go on streaming
//! the current chunk while the next one is planned (OpenVLA-OFT's chunks executed on time).
//! Commands run in the order sent; a step's outcome comes back on the channel its request
//! names, or to the worker's inbox ([`Shared::deliver_plan`]).

use std::panic::AssertUnwindSafe;
use std::sync::mpsc;
use std::sync::Arc;
use std::thread::JoinHandle;

use anyhow::{Context as _, Result};

use super::shared::{Fault, Frame, Shared, StepOutcome};
use crate::policy::{CacheConfig, Engine};
use crate::runtime::{self, Admitted, Needs};

/// A frame admitted to a step. The frames come still encoded: decoding a large or
/// compressed frame takes milliseconds, which belong to the planner's thread, not the
/// control clock's.
pub struct Inputs {
    pub camera: Arc<Frame>,
    /// With OpenVLA-OFT's wrist frame and proprio, paired.
    pub admitted: Admitted<Arc<Frame>>,
    pub max_pixels: u64,
}

impl Inputs {
    fn decode(&self) -> Result<(image::RgbImage, Admitted<image::RgbImage>), (Fault, String)> {
        let decode = |frame: &Frame, what: &str| {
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
    Step {
        id: u64,
        inputs: Inputs,
        instruction: String,
        /// `None`: deliver to the worker's inbox.
        reply: Option<mpsc::Sender<StepOutcome>>,
    },
    Reset,
    SetCache(CacheConfig, mpsc::Sender<Result<()>>),
}

pub struct Planner {
    commands: mpsc::Sender<Command>,
    thread: JoinHandle<Engine>,
    /// What the checkpoint takes beside the camera image.
    pub needs: Needs,
    next_id: u64,
}

impl Planner {
    pub fn start(engine: Engine, shared: Arc<Shared>) -> Result<Self> {
        let needs = runtime::needs(&engine);
        let (commands, inbox) = mpsc::channel();
        let thread = std::thread::Builder::new()
            .name("planner".into())
            .spawn(move || serve(engine, &shared, inbox))
            .context("cannot start the planner thread")?;
        Ok(Self {
            commands,
            thread,
            needs,
            next_id: 0,
        })
    }

    fn send(&self, command: Command) {
        // The thread ends only when this sender is dropped (or it panicked outside a step,
        // which `finish` reports).
        let _ = self.commands.send(command);
    }

    /// Plans one step and waits for it.
    pub fn step(&mut self, inputs: Inputs, instruction: String) -> StepOutcome {
        let (reply, outcome) = mpsc::channel();
        self.next_id += 1;
        self.send(Command::Step {
            id: self.next_id,
            inputs,
            instruction,
            reply: Some(reply),
        });
        outcome
            .recv()
            .unwrap_or_else(|_| Err((Fault::Failed, "the planner thread is gone".into())))
    }

    /// Starts planning one step; its outcome reaches the worker's inbox under the id
    /// returned.
    pub fn dispatch(&mut self, inputs: Inputs, instruction: String) -> u64 {
        self.next_id += 1;
        self.send(Command::Step {
            id: self.next_id,
            inputs,
            instruction,
            reply: None,
        });
        self.next_id
    }

    pub fn reset(&self) {
        self.send(Command::Reset);
    }

    pub fn set_cache_config(&self, config: CacheConfig) -> Result<()> {
        let (reply, done) = mpsc::channel();
        self.send(Command::SetCache(config, reply));
        done.recv().context("the planner thread is gone")?
    }

    /// Ends the thread and takes the engine back.
    pub fn finish(self) -> Engine {
        drop(self.commands);
        self.thread
            .join()
            .unwrap_or_else(|_| panic!("the planner thread panicked outside a step"))
    }
}

fn serve(mut engine: Engine, shared: &Shared, commands: mpsc::Receiver<Command>) -> Engine {
    for command in commands {
        match command {
            Command::Step {
                id,
                inputs,
                instruction,
                reply,
            } => {
                let outcome = step(&mut engine, &inputs, &instruction);
                match reply {
                    Some(reply) => {
                        let _ = reply.send(outcome);
                    }
                    None => shared.deliver_plan(id, outcome),
                }
            }
            Command::Reset => engine.reset(),
            Command::SetCache(config, reply) => {
                let _ = reply.send(engine.set_cache_config(config));
            }
        }
    }
    engine
}

/// Runs the engine on one step. A panic inside it must not end the node: it becomes a
/// fault, and the episode restarts cold rather than trust state left half-written.
fn step(engine: &mut Engine, inputs: &Inputs, instruction: &str) -> StepOutcome {
    let (camera, admitted) = inputs.decode()?;
    let step = std::panic::catch_unwind(AssertUnwindSafe(|| {
        admitted.run(engine, camera, instruction)
    }));
    match step {
        Ok(Ok(stepped)) => Ok(stepped.report),
        Ok(Err(e)) => Err((Fault::Failed, format!("inference failed: {e:#}"))),
        Err(panic) => {
            engine.reset();
            let what = panic
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| panic.downcast_ref::<&str>().copied())
                .unwrap_or("unknown panic");
            Err((
                Fault::Failed,
                format!("inference panicked: {what}; episode reset"),
            ))
        }
    }
}
