//! Every frame received ends in one counter, with or without a worker to take it.

use super::*;
use crate::msgs::{Header, Image, Time};
use crate::runtime::image::EncodedFrame;

fn frame(seq: i64) -> EncodedFrame {
    EncodedFrame::Raw(Image {
        header: Header {
            stamp: Time::from_nanos(seq),
            frame_id: "cam".into(),
        },
        ..Default::default()
    })
}

fn accounted(c: &Counters) -> u64 {
    c.frames_dropped
        + c.frames_rejected
        + c.frames_stale
        + c.frames_without_instruction
        + c.frames_incomplete
        + c.steps_failed
        + c.actions_nonfinite
        + c.actions_refused
        + c.frames_planned
}

#[test]
fn frames_received_while_not_active_are_dropped_at_once() {
    let shared = Shared::new(Settings::default());
    shared.set_lifecycle_state("inactive", false);
    for seq in 0..3 {
        shared.offer_frame(frame(seq));
    }
    let c = shared.counters();
    assert_eq!((c.frames_received, c.frames_dropped), (3, 3));
    assert_eq!(accounted(&c), c.frames_received);
    assert!(
        lock(&shared.inbox).frame.is_none(),
        "nothing waits for a worker"
    );
}

#[test]
fn what_a_stopped_worker_left_is_dropped_and_counted() {
    let shared = Shared::new(Settings::default());
    shared.set_lifecycle_state("active", true);
    shared.offer_frame(frame(0));
    // A plan that came back after the worker stopped, and one it had not taken yet.
    shared.deliver_plan(1, Err((Fault::Failed, "late".into())));
    shared.deliver_plan(2, Err((Fault::Failed, "later".into())));
    assert_eq!(shared.counters().frames_dropped, 1, "the plan replaced");
    shared.stop_worker();
    shared.set_lifecycle_state("inactive", false);
    shared.drop_unclaimed();
    assert_eq!(
        shared.counters().frames_dropped,
        3,
        "the frame and the plan left"
    );
    shared.prepare_worker();
    assert_eq!(shared.counters().frames_dropped, 3, "nothing counted twice");
    let inbox = lock(&shared.inbox);
    assert!(!inbox.shutdown && inbox.frame.is_none() && inbox.planned.is_none());
}

/// Each fault bumps its own counter, and /diagnostics lists every counter first, in the
/// table's order, beside the node's state.
#[test]
fn every_fault_has_its_counter_and_diagnostics_list_them_all() {
    let shared = Shared::new(Settings::default());
    let faults = [
        Fault::Rejected,
        Fault::Stale,
        Fault::Incomplete,
        Fault::Failed,
        Fault::NonFinite,
        Fault::Instruction,
        Fault::Undecodable,
        Fault::PublisherLost,
        Fault::Limited,
    ];
    let mut bumped = Vec::new();
    for fault in faults {
        let before = shared.counters().named();
        shared.fault(fault, format!("{fault:?}"));
        let after = shared.counters().named();
        let moved: Vec<_> = before
            .iter()
            .zip(&after)
            .filter(|(b, a)| b.1 != a.1)
            .map(|(b, _)| b.0)
            .collect();
        assert_eq!(moved.len(), 1, "{fault:?} bumped {moved:?}");
        bumped.push(moved[0]);
    }
    bumped.dedup();
    assert_eq!(bumped.len(), faults.len(), "two faults share a counter");

    let array = shared.diagnostic_array("/gated_vla_node");
    let keys: Vec<&str> = array.status[0]
        .values
        .iter()
        .map(|kv| kv.key.as_str())
        .collect();
    let counters: Vec<&str> = shared.counters().named().iter().map(|c| c.0).collect();
    assert_eq!(keys[..counters.len()], counters[..]);
    assert_eq!(counters[0], "frames_received");
    for key in [
        "command_rate_hz",
        "instruction",
        "last_error",
        "lifecycle_state",
    ] {
        assert!(keys.contains(&key), "{key}");
    }
}
