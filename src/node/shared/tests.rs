//! Every frame received ends in one counter, with or without a worker to take it.

use super::*;
use crate::msgs::Image;

fn frame(seq: i64) -> Frame {
    Frame::Raw(Image {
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
