//! The `RunPolicy` action (gated_vla_msgs/action/RunPolicy): "run this instruction until
//! done". A goal starts a new episode on its instruction; each planned step is feedback;
//! it ends on a true on `/vla/task_success` (succeeded), at `max_steps` or `max_duration`,
//! on cancel, or when a new goal preempts it. Its end stops commands at once: the worker
//! publishes nothing planned before it ([`Shared::stop_task`]) and sends a zero twist.

use std::pin::Pin;
use std::time::{Duration, Instant};

use anyhow::Result;
use futures::stream::FuturesUnordered;
use futures::{pin_mut, FutureExt, StreamExt};
use ros2_client::action::{AsyncActionServer, ExecutingGoalHandle, GoalEndStatus};
use ros2_client::{Message, Subscription};

use super::events::{StepEvent, StepEvents};
use super::ros::entities::{subscription_qos, Reliability, Wiring};
use super::shared::Shared;
use crate::action::ACTION_DIM;
use crate::msgs::{self, RunPolicyFeedback, RunPolicyGoal, RunPolicyOutcome, RunPolicyResult};
use crate::ros::SUCCESS_TOPIC;

impl Message for RunPolicyGoal {}
impl Message for RunPolicyResult {}
impl Message for RunPolicyFeedback {}

type Server = AsyncActionServer<RunPolicyGoal, RunPolicyResult, RunPolicyFeedback>;
type Handle = ExecutingGoalHandle<RunPolicyGoal>;

/// Faults in a row (frames rejected, steps failed or refused, with no step planned between)
/// that end a goal with FAULT: the policy cannot make progress on what it is given.
pub const MAX_FAULTS_IN_A_ROW: u32 = 5;

/// The goal being run.
struct Running {
    handle: Handle,
    goal: RunPolicyGoal,
    started: Instant,
    steps: u32,
    gate_fired: u32,
    last_action: [f64; ACTION_DIM],
    faults_in_a_row: u32,
}

impl Running {
    fn deadline(&self) -> Option<Instant> {
        let d = self.goal.max_duration;
        (d > 0.0).then(|| self.started + Duration::from_secs_f64(d))
    }
}

pub struct RunPolicyServer {
    server: Server,
    success: Subscription<msgs::Bool>,
    events: smol::channel::Receiver<StepEvent>,
}

const ACTION: &str = "~/run_policy";

type Pending<'a> = Pin<Box<dyn std::future::Future<Output = ()> + 'a>>;

impl RunPolicyServer {
    /// The action server on `~/run_policy`, its success topic, and the sender the DDS
    /// outputs forward each step to.
    pub fn new(w: &mut Wiring) -> Result<(Self, StepEvents)> {
        let server = w.action_server(ACTION, ("gated_vla_msgs", "RunPolicy"))?;
        // rclcpp's default subscription: reliable, keep last 10.
        let qos = subscription_qos(Reliability::Reliable, 10, false);
        let success = w.subscribe(SUCCESS_TOPIC, ("std_msgs", "Bool"), &qos)?;
        let (events_tx, events) = smol::channel::unbounded();
        let server = Self {
            server: AsyncActionServer::new(server),
            success,
            events,
        };
        Ok((server, events_tx))
    }

    /// Serves goals until the node stops.
    pub async fn run(&self, shared: &Shared) {
        let mut running: Option<Running> = None;
        // Results wait for the client's result request: never in the loop's way.
        let mut results: FuturesUnordered<Pending> = FuturesUnordered::new();
        let success = self.success.async_stream();
        pin_mut!(success);
        loop {
            let deadline = running.as_ref().and_then(Running::deadline);
            let timer = async move {
                match deadline {
                    Some(t) => {
                        smol::Timer::at(t).await;
                    }
                    None => futures::future::pending::<()>().await,
                }
            };
            futures::select! {
                goal = self.server.receive_new_goal().fuse() => {
                    let Ok(new) = goal else { continue };
                    if let Some(old) = running.take() {
                        results.push(self.end_goal(shared, old, RunPolicyOutcome::Preempted,
                            "preempted by a new goal".into()));
                    }
                    running = self.start(shared, new).await;
                }
                cancel = self.server.receive_cancel_request().fuse() => {
                    let Ok(cancel) = cancel else { continue };
                    let ours = running.as_ref().filter(|r| cancel.contains_goal(&r.handle.goal_id()));
                    let ids: Vec<_> = ours.map(|r| r.handle.goal_id()).into_iter().collect();
                    if !ids.is_empty() {
                        // Stop first: nothing planned before the cancel goes out.
                        shared.stop_task();
                    }
                    if let Err(e) = self.server.respond_to_cancel_requests(&cancel, ids.into_iter()).await {
                        tracing::warn!("cannot answer a RunPolicy cancel request: {e:?}");
                    }
                    if ours.is_some() {
                        let r = running.take().expect("the goal being canceled");
                        results.push(self.end_goal(shared, r, RunPolicyOutcome::Canceled,
                            "canceled".into()));
                    }
                }
                event = self.events.recv().fuse() => {
                    let (Ok(event), Some(r)) = (event, running.as_mut()) else { continue };
                    if let Some((outcome, message)) = self.on_event(r, event).await {
                        let r = running.take().expect("the goal that ended");
                        results.push(self.end_goal(shared, r, outcome, message));
                    }
                }
                done = success.next() => {
                    let is_true = matches!(done, Some(Ok((msgs::Bool { data: true }, _))));
                    if let (true, Some(mut r)) = (is_true, running.take()) {
                        // Steps published before the success was heard are the goal's: count
                        // them first (one that reached max_steps ended it before).
                        let (outcome, message) = self.catch_up(&mut r).await.unwrap_or((
                            RunPolicyOutcome::Succeeded,
                            format!("true on {SUCCESS_TOPIC}"),
                        ));
                        results.push(self.end_goal(shared, r, outcome, message));
                    }
                }
                _ = timer.fuse() => {
                    if let Some(r) = running.take() {
                        let message = format!("max_duration {} s", r.goal.max_duration);
                        results.push(self.end_goal(shared, r, RunPolicyOutcome::TimedOut, message));
                    }
                }
                _ = results.select_next_some() => {}
            }
        }
    }

    /// Accepts a goal and starts its episode; `None` when the goal was refused.
    async fn start(
        &self,
        shared: &Shared,
        new: ros2_client::action::NewGoalHandle<RunPolicyGoal>,
    ) -> Option<Running> {
        let goal = self.server.get_new_goal(new.clone())?;
        if !shared.is_active() {
            tracing::warn!("RunPolicy goal refused: the node is not active (lifecycle activate)");
            let _ = self.server.reject_goal(new).await;
            return None;
        }
        let bad_duration = goal.max_duration.is_nan() || goal.max_duration < 0.0;
        if goal.instruction.trim().is_empty() || bad_duration {
            tracing::warn!("RunPolicy goal refused: it needs an instruction and max_duration >= 0");
            let _ = self.server.reject_goal(new).await;
            return None;
        }
        let accepted = self.server.accept_goal(new).await.ok()?;
        let handle = self.server.start_executing_goal(accepted).await.ok()?;
        tracing::info!(instruction = %goal.instruction, max_steps = goal.max_steps,
            max_duration = goal.max_duration, "RunPolicy goal accepted");
        shared.start_task(goal.instruction.clone());
        Some(Running {
            handle,
            goal,
            started: Instant::now(),
            steps: 0,
            gate_fired: 0,
            last_action: [0.0; ACTION_DIM],
            faults_in_a_row: 0,
        })
    }

    /// Takes the events already sent, in order; the outcome of the first that ends the goal.
    async fn catch_up(&self, r: &mut Running) -> Option<(RunPolicyOutcome, String)> {
        while let Ok(event) = self.events.try_recv() {
            if let Some(end) = self.on_event(r, event).await {
                return Some(end);
            }
        }
        None
    }

    /// Counts a step and sends its feedback; the outcome, and why, when it ends the goal.
    async fn on_event(
        &self,
        r: &mut Running,
        event: StepEvent,
    ) -> Option<(RunPolicyOutcome, String)> {
        match event {
            StepEvent::Action(action) => {
                r.last_action = action.action;
                None
            }
            StepEvent::Fault(reason) => {
                r.faults_in_a_row += 1;
                (r.faults_in_a_row >= MAX_FAULTS_IN_A_ROW).then(|| {
                    let message =
                        format!("{} faults in a row, the last: {reason}", r.faults_in_a_row);
                    (RunPolicyOutcome::Fault, message)
                })
            }
            StepEvent::Deactivated => Some((
                RunPolicyOutcome::Fault,
                "the node was deactivated".to_string(),
            )),
            StepEvent::Step(d) => {
                r.faults_in_a_row = 0;
                r.steps += 1;
                r.gate_fired += u32::from(d.gate_fired);
                let feedback = RunPolicyFeedback {
                    step: r.steps,
                    margin: d.margin,
                    cache_state: d.cache_state,
                    gate_rate: r.gate_fired as f32 / r.steps as f32,
                    last_action: r.last_action,
                };
                if let Err(e) = self
                    .server
                    .publish_feedback(r.handle.clone(), feedback)
                    .await
                {
                    tracing::warn!("cannot publish RunPolicy feedback: {e:?}");
                }
                let max = r.goal.max_steps;
                (max > 0 && r.steps >= max)
                    .then(|| (RunPolicyOutcome::MaxSteps, format!("{} steps", r.steps)))
            }
        }
    }

    /// Ends a goal: commands stop now; the result goes out when the client asks for it.
    fn end_goal<'a>(
        &'a self,
        shared: &Shared,
        r: Running,
        outcome: RunPolicyOutcome,
        message: String,
    ) -> Pending<'a> {
        shared.stop_task();
        tracing::info!(?outcome, steps = r.steps, "RunPolicy goal ended: {message}");
        let status = match outcome {
            RunPolicyOutcome::Succeeded => GoalEndStatus::Succeeded,
            RunPolicyOutcome::Canceled => GoalEndStatus::Canceled,
            _ => GoalEndStatus::Aborted,
        };
        let result = RunPolicyResult {
            outcome: outcome as u8,
            steps: r.steps,
            message,
        };
        Box::pin(async move {
            if let Err(e) = self
                .server
                .send_result_response(r.handle, status, result)
                .await
            {
                tracing::warn!("cannot send the RunPolicy result: {e:?}");
            }
        })
    }
}
