//! The worker without DDS: frames offered to [`Shared`] as the callbacks offer them, the
//! embedded policy, and a recorder for what would be published.

use std::sync::Mutex;

use super::*;
use crate::msgs::{CacheDiagnostics, Header, Image, Time};
use crate::node::overlay::CacheOverlay;
use crate::policy::StepReport;
use crate::runtime::{EngineSpec, FrameStamp, GuardedChunk};

const SECOND: i64 = 1_000_000_000;
const SIDE: u32 = 64;

#[derive(Default)]
struct Recorder {
    actions: Mutex<Vec<msgs::Action>>,
    chunks: Mutex<Vec<msgs::ActionChunk>>,
    diagnostics: Mutex<Vec<CacheDiagnostics>>,
    twists: Mutex<Vec<msgs::TwistStamped>>,
    poses: Mutex<Vec<msgs::PoseStamped>>,
    grippers: Mutex<Vec<f64>>,
    gripper_goals: Mutex<Vec<msgs::GripperCommandGoal>>,
    overlays: Mutex<Vec<CacheOverlay>>,
}

impl Outputs for Arc<Recorder> {
    fn action(&self, msg: msgs::Action) -> Result<(), String> {
        self.actions.lock().unwrap().push(msg);
        Ok(())
    }

    fn chunk(&self, msg: msgs::ActionChunk) -> Result<(), String> {
        self.chunks.lock().unwrap().push(msg);
        Ok(())
    }

    fn diagnostics(&self, msg: CacheDiagnostics) -> Result<(), String> {
        self.diagnostics.lock().unwrap().push(msg);
        Ok(())
    }

    fn twist(&self, msg: msgs::TwistStamped) -> Result<(), String> {
        self.twists.lock().unwrap().push(msg);
        Ok(())
    }

    fn pose(&self, msg: msgs::PoseStamped) -> Result<(), String> {
        self.poses.lock().unwrap().push(msg);
        Ok(())
    }

    fn gripper(&self, msg: msgs::Float64) -> Result<(), String> {
        self.grippers.lock().unwrap().push(msg.data);
        Ok(())
    }

    fn gripper_goal(&self, goal: msgs::GripperCommandGoal) -> Result<(), String> {
        self.gripper_goals.lock().unwrap().push(goal);
        Ok(())
    }

    fn overlay(&self, overlay: CacheOverlay) -> Result<bool, String> {
        self.overlays.lock().unwrap().push(overlay);
        Ok(true)
    }
}

/// The defaults with commands enabled (the parameter's default is off).
fn enabled() -> Settings {
    let mut s = Settings::default();
    s.commands.enable_output = true;
    s
}

/// Every command output on, as a robot wired to MoveIt Servo and a gripper controller.
fn wired() -> Settings {
    let mut s = enabled();
    let c = &mut s.commands;
    c.twist_output = true;
    c.pose_output = true;
    c.gripper_output = true;
    c.gripper_action = true;
    c.twist_scale.linear = [1.0, 2.0, 1.0];
    s
}

fn worker(settings: Settings) -> (Worker<Arc<Recorder>>, Arc<Shared>, Arc<Recorder>) {
    let engine = EngineSpec::default().build().unwrap();
    let shared = Arc::new(Shared::new(settings));
    shared.set_lifecycle_state("active", true);
    let recorder = Arc::new(Recorder::default());
    let scheduler = super::super::planner::Scheduler::start().unwrap();
    let worker = Worker::new(
        engine,
        Arc::clone(&shared),
        Arc::clone(&recorder),
        &scheduler,
    )
    .unwrap();
    (worker, shared, recorder)
}

fn now_ns() -> i64 {
    crate::runtime::Clock::System.now_ns().unwrap()
}

fn frame(stamp_ns: i64, encoding: &str, shade: u8) -> EncodedFrame {
    let data = (0..SIDE * SIDE * 3).map(|i| (i as u8) ^ shade).collect();
    EncodedFrame::Raw(Image {
        header: Header {
            stamp: Time::from_nanos(stamp_ns),
            frame_id: "cam".into(),
        },
        height: SIDE,
        width: SIDE,
        encoding: encoding.into(),
        is_bigendian: 0,
        step: SIDE * 3,
        data,
    })
}

/// A step planned without frames kept (no overlay viewer).
fn planned_step(report: StepReport) -> StepOutcome {
    Ok(super::super::shared::PlannedStep {
        report,
        frames: None,
    })
}

/// What the worker would do with what was offered since the last call.
fn handle_pending(worker: &mut Worker<Arc<Recorder>>) {
    let work = worker.next().expect("work is pending");
    worker.handle(work);
}

#[test]
fn every_frame_received_ends_in_exactly_one_counter() {
    let (mut w, shared, out) = worker(enabled());
    shared.offer_frame(frame(now_ns(), "rgb8", 0));
    handle_pending(&mut w);
    assert_eq!(shared.counters().frames_without_instruction, 1);

    shared.offer_instruction("pick up the red block".into());
    shared.offer_frame(frame(now_ns(), "rgb8", 1));
    handle_pending(&mut w);
    assert_eq!(shared.counters().frames_planned, 1);
    assert_eq!(out.actions.lock().unwrap().len(), 1);
    assert_eq!(out.chunks.lock().unwrap().len(), 1);
    assert_eq!(out.diagnostics.lock().unwrap().len(), 1);

    // Three frames before the worker looks: the latest wins, two are dropped.
    for shade in 2..5 {
        shared.offer_frame(frame(now_ns(), "rgb8", shade));
    }
    handle_pending(&mut w);
    shared.offer_frame(frame(now_ns(), "nv12", 5));
    handle_pending(&mut w);
    shared.offer_frame(frame(now_ns() - 5 * SECOND, "rgb8", 6));
    handle_pending(&mut w);

    let c = shared.counters();
    assert_eq!(
        (
            c.frames_dropped,
            c.frames_rejected,
            c.frames_stale,
            c.frames_planned
        ),
        (2, 1, 1, 2)
    );
    let accounted = c.frames_dropped
        + c.frames_rejected
        + c.frames_stale
        + c.frames_without_instruction
        + c.frames_incomplete
        + c.steps_failed
        + c.actions_nonfinite
        + c.frames_planned;
    assert_eq!((accounted, c.frames_received), (7, 7));
    let actions = out.actions.lock().unwrap();
    assert_eq!(actions.len() as u64, c.actions_published);
    assert_eq!(
        (actions[1].episode, actions[1].step),
        (actions[0].episode, 1),
        "the same instruction continues the episode"
    );
}

#[test]
fn under_sim_time_staleness_follows_the_clock_topic() {
    let (mut w, shared, out) = worker(Settings {
        use_sim_time: true,
        stale_image_timeout: 1.0,
        ..enabled()
    });
    shared.offer_instruction("pick up the red block".into());
    shared.offer_clock(msgs::Clock {
        clock: Time::from_nanos(100 * SECOND),
    });
    // Stamped in sim time, decades behind the wall clock: fresh by /clock.
    shared.offer_frame(frame(100 * SECOND - SECOND / 2, "rgb8", 0));
    handle_pending(&mut w);
    shared.offer_frame(frame(50 * SECOND, "rgb8", 1));
    handle_pending(&mut w);
    let c = shared.counters();
    assert_eq!((c.frames_planned, c.frames_stale), (1, 1));
    let actions = out.actions.lock().unwrap();
    assert_eq!(
        actions[0].header.stamp,
        Time::from_nanos(100 * SECOND - SECOND / 2)
    );
}

#[test]
fn a_chunk_streams_one_row_per_control_tick() {
    let (mut w, shared, out) = worker(Settings {
        control_rate: 1000.0,
        ..enabled()
    });
    let rows: Vec<Vec<f64>> = (0..3).map(|r| vec![r as f64; 7]).collect();
    let report = StepReport {
        action_chunk: rows.clone(),
        token_ids: (0..21).collect(),
        ..StepReport::default()
    };
    let guarded = Ok(GuardedChunk { rows, clipped: 0 });
    let record = StepRecord::new(FrameStamp::default(), report, guarded);
    w.chunk = Some(Chunk { record, next: 1 });
    for _ in 0..3 {
        std::thread::sleep(Duration::from_millis(2));
        w.tick();
    }
    let actions = out.actions.lock().unwrap();
    let streamed: Vec<(u32, f64, u32)> = actions
        .iter()
        .map(|a| (a.chunk_index, a.action[0], a.token_ids[0]))
        .collect();
    // Rows 1 and 2 with their own tokens; then the chunk is spent and, with no frame in
    // the inbox, nothing is planned.
    assert_eq!(streamed, [(1, 1.0, 7), (2, 2.0, 14)]);
    assert_eq!(shared.counters().actions_published, 2);
    assert!(w.clock.is_some());
}

#[test]
fn commands_follow_each_action_and_none_goes_out_while_output_is_disabled() {
    let mut settings = wired();
    settings.commands.enable_output = false;
    let (mut w, shared, out) = worker(settings);
    shared.offer_instruction("pick up the red block".into());
    let t0 = now_ns();
    shared.offer_frame(frame(t0, "rgb8", 0));
    handle_pending(&mut w);
    assert!(out.actions.lock().unwrap().is_empty());
    assert!(out.twists.lock().unwrap().is_empty() && out.grippers.lock().unwrap().is_empty());
    let diagnostics = out.diagnostics.lock().unwrap().clone();
    assert_eq!(diagnostics.len(), 1, "diagnostics go out while disabled");
    assert!(!diagnostics[0].commands_enabled);

    shared
        .apply_setting("enable_output", &ros2_client::ParameterValue::Boolean(true))
        .unwrap();
    let ee = msgs::PoseStamped {
        header: Header::default(),
        pose: msgs::Pose {
            position: [0.4, 0.0, 0.3].into(),
            orientation: msgs::Quaternion::default(),
        },
    };
    shared.offer_ee_pose(ee);
    for (i, dt) in [(1u8, 0), (2, SECOND / 5)] {
        shared.offer_frame(frame(t0 + SECOND + dt, "rgb8", i));
        handle_pending(&mut w);
    }
    let actions = out.actions.lock().unwrap().clone();
    assert_eq!(actions.len(), 2);
    let twists = out.twists.lock().unwrap().clone();
    assert_eq!(twists.len(), 1, "the first frame's period is not known yet");
    let a = actions[1].action;
    let t = twists[0].twist;
    let want = [
        a[0] / 0.2,
        2.0 * a[1] / 0.2,
        a[2] / 0.2,
        a[3] / 0.2,
        a[4] / 0.2,
        a[5] / 0.2,
    ];
    let got = [
        t.linear.x,
        t.linear.y,
        t.linear.z,
        t.angular.x,
        t.angular.y,
        t.angular.z,
    ];
    for (g, w) in got.iter().zip(want) {
        assert!((g - w).abs() < 1e-9, "{got:?} vs {want:?}");
    }
    assert_eq!(twists[0].header.frame_id, "base_link");
    let poses = out.poses.lock().unwrap().clone();
    assert_eq!(poses.len(), 2);
    let p = poses[1].pose.position;
    assert!((p.x - (0.4 + a[0])).abs() < 1e-12 && (p.z - (0.3 + a[2])).abs() < 1e-12);
    let grippers = out.grippers.lock().unwrap().clone();
    assert_eq!(grippers, [actions[0].action[6], a[6]]);
    let goals = out.gripper_goals.lock().unwrap().len();
    assert!(
        (1..=2).contains(&goals),
        "the first value sets the gripper's state"
    );
    assert_eq!(shared.counters().gripper_goals, goals as u64);
}

#[test]
fn the_watchdog_stops_the_arm_once_when_frames_stop() {
    let mut settings = wired();
    settings.commands.watchdog_timeout = 0.05;
    settings.control_rate = 0.0;
    let (mut w, shared, out) = worker(settings);
    shared.offer_instruction("pick up the red block".into());
    shared.offer_frame(frame(now_ns(), "rgb8", 0));
    handle_pending(&mut w);
    let last_frame = Instant::now();
    shared.offer_frame(frame(now_ns(), "rgb8", 1));
    handle_pending(&mut w);
    assert_eq!(out.twists.lock().unwrap().len(), 1);
    let work = w.next().expect("the watchdog wakes the worker");
    assert!(work.watchdog && work.observation.is_none());
    assert!(last_frame.elapsed() >= Duration::from_millis(50));
    w.handle(work);
    let twists = out.twists.lock().unwrap().clone();
    assert_eq!(twists.len(), 2);
    assert_eq!(twists[1].twist, msgs::Twist::default(), "a zero twist");
    assert_eq!(shared.counters().watchdog_stops, 1);
    assert!(!w.commander.armed, "once per outage");
}

/// A chunk of `n` rows whose x is `base + row`: each action names its chunk and row.
fn chunk_record(base: f64, n: usize) -> (StepReport, Vec<Vec<f64>>) {
    let rows: Vec<Vec<f64>> = (0..n)
        .map(|r| {
            let mut row = vec![0.0; 7];
            row[0] = base + r as f64;
            row
        })
        .collect();
    let report = StepReport {
        action_chunk: rows.clone(),
        token_ids: vec![0; 7 * n],
        ..StepReport::default()
    };
    (report, rows)
}

#[test]
fn a_chunk_planned_early_takes_over_without_a_gap_or_a_step_back() {
    let mut settings = enabled();
    settings.control_rate = 1000.0;
    settings.replan_remaining = 3;
    let (mut w, shared, out) = worker(settings);
    let (report, rows) = chunk_record(100.0, 4);
    let record = StepRecord::new(
        FrameStamp::default(),
        report,
        Ok(GuardedChunk { rows, clipped: 0 }),
    );
    w.chunk = Some(Chunk { record, next: 1 });
    // The next chunk is being planned from here (as a tick with a frame would dispatch it).
    let fresh = FrameStamp {
        stamp_ns: now_ns(),
        frame_id: "cam".into(),
    };
    w.pending = Some(Pending {
        id: 7,
        frame: fresh,
        received: Instant::now(),
        ticks: w.ticks,
        dispatched: Instant::now(),
    });
    for _ in 0..2 {
        std::thread::sleep(Duration::from_millis(2));
        w.tick();
    }
    // Two actions of the old chunk went out while it was planned: its rows 0 and 1 are
    // history, and row 2 follows the old chunk's row 2 on the next tick.
    let (report, _) = chunk_record(200.0, 8);
    w.arrived(7, planned_step(report));
    assert_eq!(w.chunk.as_ref().map(|c| c.next), Some(2));
    for _ in 0..3 {
        std::thread::sleep(Duration::from_millis(2));
        w.tick();
    }
    let sent: Vec<f64> = out
        .actions
        .lock()
        .unwrap()
        .iter()
        .map(|a| a.action[0])
        .collect();
    assert_eq!(sent, [101.0, 102.0, 202.0, 203.0, 204.0]);
    assert_eq!(shared.counters().actions_skipped, 2);
    assert_eq!(
        out.chunks.lock().unwrap().len(),
        1,
        "the new chunk's message"
    );
    // A plan that was overtaken (a reset, an instruction) is dropped when it comes back.
    w.arrived(8, planned_step(chunk_record(300.0, 8).0));
    assert_eq!(
        w.chunk.as_ref().map(|c| c.record.published[0][0]),
        Some(200.0)
    );
}

#[test]
fn a_chunk_that_arrives_short_has_the_next_planned_at_once() {
    let mut settings = enabled();
    settings.control_rate = 1000.0;
    settings.replan_remaining = 3;
    let (mut w, shared, _out) = worker(settings);
    w.instruction = Some("pick up the block".into());
    w.pending = Some(Pending {
        id: 7,
        frame: FrameStamp::default(),
        received: Instant::now(),
        ticks: w.ticks,
        dispatched: Instant::now(),
    });
    let (report, rows) = chunk_record(100.0, 3);
    let record = StepRecord::new(
        FrameStamp::default(),
        report,
        Ok(GuardedChunk { rows, clipped: 0 }),
    );
    w.chunk = Some(Chunk { record, next: 0 });
    for _ in 0..2 {
        std::thread::sleep(Duration::from_millis(2));
        w.tick();
    }
    shared.offer_frame(frame(now_ns(), "rgb8", 0));
    // The planning took two actions' time: of its four rows two are left, fewer than
    // replan_remaining, so the next plan starts now rather than a tick later.
    w.arrived(7, planned_step(chunk_record(200.0, 4).0));
    assert_eq!(w.chunk.as_ref().map(|c| c.next), Some(2));
    assert!(w.pending.as_ref().is_some_and(|p| p.id != 7));
    assert!(
        lock(&shared.inbox).frame.is_none(),
        "planned from the frame"
    );
}

#[test]
fn the_clock_keeps_its_phase_and_skips_what_an_overrun_passed() {
    let t0 = Instant::now();
    let period = Duration::from_millis(100);
    let mut clock = ControlClock::new(period, t0);
    // On time: the next tick is one period on, whenever the tick ran.
    assert_eq!(clock.advance(t0, t0 + Duration::from_millis(30)), 0);
    assert_eq!(clock.next, t0 + period);
    // Busy for 2.5 periods: two ticks passed and are skipped; the grid stays on t0 + k x 100.
    let due = clock.next;
    assert_eq!(clock.advance(due, due + Duration::from_millis(250)), 2);
    assert_eq!(clock.next, t0 + 4 * period);
}

#[test]
fn a_command_covers_the_ticks_until_the_next_plan_is_back() {
    let t0 = Instant::now();
    let mut clock = ControlClock::new(Duration::from_millis(100), t0);
    assert_eq!(
        clock.ticks_until(t0, t0),
        1,
        "nothing measured yet: one period"
    );
    clock.plan_took(Duration::from_millis(40));
    assert_eq!(
        clock.ticks_until(t0, t0),
        1,
        "a step that fits in the period"
    );
    let mut slow = ControlClock::new(Duration::from_millis(100), t0);
    slow.plan_took(Duration::from_millis(250));
    assert_eq!(
        slow.ticks_until(t0, t0),
        3,
        "back at 250 ms: out on the tick at 300 ms"
    );
    // Dispatched 60 ms before this tick: back 190 ms after it.
    assert_eq!(slow.ticks_until(t0 + Duration::from_millis(60), t0), 2);
}

#[test]
fn a_plan_arriving_between_ticks_waits_for_the_next_tick() {
    let mut settings = wired();
    settings.control_rate = 20.0;
    let (mut w, shared, out) = worker(settings);
    w.instruction = Some("pick up the block".into());
    let start = Instant::now();
    // The first tick well ahead, so a loaded machine cannot make it due too early.
    let first_tick = start + Duration::from_millis(300);
    w.clock = Some(ControlClock::new(Duration::from_millis(50), first_tick));
    w.pending = Some(Pending {
        id: 3,
        frame: FrameStamp {
            stamp_ns: now_ns(),
            frame_id: "cam".into(),
        },
        received: start,
        ticks: w.ticks,
        dispatched: start,
    });
    w.arrived(3, planned_step(chunk_record(100.0, 1).0));
    assert!(
        out.actions.lock().unwrap().is_empty(),
        "sent on arrival, off the beat"
    );
    w.tick();
    assert!(
        out.actions.lock().unwrap().is_empty(),
        "the tick is not due yet"
    );
    std::thread::sleep(first_tick.saturating_duration_since(Instant::now()));
    w.tick();
    let actions = out.actions.lock().unwrap();
    assert_eq!(actions.len(), 1);
    assert_eq!(actions[0].action[0], 100.0);
    // The twist spreads the delta over the time it stands for: here, one period (the plan
    // took ~0 ms), so x velocity = 100 / 0.05 s, scaled 1.0.
    let twists = out.twists.lock().unwrap();
    assert!(
        (twists[0].twist.linear.x - 100.0 / 0.05).abs() < 1e-9,
        "{:?}",
        twists[0]
    );
    drop(actions);
    // A second tick with nothing new sends nothing and is counted.
    let next = w.clock.as_ref().unwrap().next;
    std::thread::sleep(next.saturating_duration_since(Instant::now()));
    w.tick();
    assert_eq!(out.actions.lock().unwrap().len(), 1);
    assert_eq!(shared.counters().ticks_without_command, 1);
}

#[test]
fn the_instruction_survives_a_deactivate_and_activate() {
    let (mut w, shared, out) = worker(enabled());
    shared.offer_instruction("pick up the red block".into());
    shared.offer_frame(frame(now_ns(), "rgb8", 0));
    handle_pending(&mut w);
    assert_eq!(shared.counters().frames_planned, 1);

    // Deactivate as the lifecycle does: the worker stops, the engine drops its cache.
    shared.stop_worker();
    let (mut engine, outputs) = w.run();
    engine.reset();
    shared.prepare_worker();
    let scheduler = super::super::planner::Scheduler::start().unwrap();
    let mut w = Worker::new(engine, Arc::clone(&shared), outputs, &scheduler).unwrap();

    shared.offer_frame(frame(now_ns(), "rgb8", 1));
    handle_pending(&mut w);
    let c = shared.counters();
    assert_eq!((c.frames_planned, c.frames_without_instruction), (2, 0));
    let actions = out.actions.lock().unwrap();
    assert_eq!(
        actions.len(),
        2,
        "the second activation answers its first frame"
    );
    assert_eq!(
        (actions[1].episode, actions[1].step),
        (actions[0].episode + 1, 0),
        "a new episode (the cache was dropped), its count kept"
    );
}

#[test]
fn a_step_overtaken_by_a_goal_or_reset_is_counted_dropped_not_published() {
    let (mut w, shared, out) = worker(enabled());
    let (report, _) = chunk_record(1.0, 1);
    shared.start_task("put the bowl on the plate".into());
    let planned = Planned {
        frame: FrameStamp::default(),
        received: Instant::now(),
        outcome: planned_step(report),
    };
    w.send_planned(planned, 0);
    // A plan the worker no longer waits for (a reset or new instruction came between).
    w.arrived(7, planned_step(chunk_record(2.0, 1).0));
    assert!(out.actions.lock().unwrap().is_empty());
    let c = shared.counters();
    assert_eq!((c.frames_dropped, c.frames_planned), (2, 0));
}

mod overlay;
