//! OpenVLA-OFT's inputs beside the camera frame: the latest wrist image and proprio, paired
//! with a camera frame only when stamped within `max_sync_skew` of it. The node and replay
//! keep them the same way, so replay leaves out exactly the frames the node would.

use std::sync::Arc;

use thiserror::Error;

/// A value with the stamp of the message it came in (nanoseconds of its clock).
#[derive(Debug, Clone)]
pub struct Stamped<T> {
    pub stamp_ns: i64,
    pub value: T,
}

/// What a checkpoint takes beside the camera image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Needs {
    pub wrist: bool,
    pub proprio: bool,
}

#[derive(Debug, Clone, Error, PartialEq)]
pub enum CompanionError {
    #[error("no {0} yet: this checkpoint takes one per step")]
    Missing(&'static str),
    #[error("{what} stamped {skew:.3} s from the camera frame, past max_sync_skew {max} s")]
    OutOfSync {
        what: &'static str,
        skew: f64,
        max: f64,
    },
}

/// The latest wrist image (`W`: decoded, or a message still to decode) and proprio.
#[derive(Debug, Clone)]
pub struct Companions<W> {
    pub wrist: Option<Stamped<W>>,
    pub proprio: Option<Stamped<Arc<[f64]>>>,
}

impl<W> Default for Companions<W> {
    fn default() -> Self {
        Self {
            wrist: None,
            proprio: None,
        }
    }
}

/// The companions that go with one camera frame.
#[derive(Debug)]
pub struct Paired<'a, W> {
    pub wrist: Option<&'a W>,
    pub proprio: Option<&'a [f64]>,
}

fn in_sync<'a, T>(
    what: &'static str,
    latest: Option<&'a Stamped<T>>,
    frame_stamp_ns: i64,
    max_sync_skew: f64,
) -> Result<&'a T, CompanionError> {
    let latest = latest.ok_or(CompanionError::Missing(what))?;
    let skew = (latest.stamp_ns - frame_stamp_ns).abs() as f64 * 1e-9;
    if max_sync_skew > 0.0 && skew > max_sync_skew {
        return Err(CompanionError::OutOfSync {
            what,
            skew,
            max: max_sync_skew,
        });
    }
    Ok(&latest.value)
}

impl<W> Companions<W> {
    /// The wrist image and proprio for a camera frame stamped `frame_stamp_ns`, or why it
    /// must be left out. `max_sync_skew` 0 checks no stamps.
    pub fn for_frame(
        &self,
        needs: Needs,
        frame_stamp_ns: i64,
        max_sync_skew: f64,
    ) -> Result<Paired<'_, W>, CompanionError> {
        let wrist = needs
            .wrist
            .then(|| {
                in_sync(
                    "wrist image",
                    self.wrist.as_ref(),
                    frame_stamp_ns,
                    max_sync_skew,
                )
            })
            .transpose()?;
        let proprio = needs
            .proprio
            .then(|| {
                in_sync(
                    "proprio",
                    self.proprio.as_ref(),
                    frame_stamp_ns,
                    max_sync_skew,
                )
            })
            .transpose()?
            .map(|p| &p[..]);
        Ok(Paired { wrist, proprio })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SECOND: i64 = 1_000_000_000;

    fn companions(wrist_at: i64, proprio_at: i64) -> Companions<&'static str> {
        Companions {
            wrist: Some(Stamped {
                stamp_ns: wrist_at,
                value: "wrist",
            }),
            proprio: Some(Stamped {
                stamp_ns: proprio_at,
                value: Arc::from(vec![0.5; 8]),
            }),
        }
    }

    #[test]
    fn only_what_the_checkpoint_needs_is_paired() {
        let c = companions(10 * SECOND, 10 * SECOND);
        let none = c.for_frame(Needs::default(), 0, 0.1).unwrap();
        assert!(none.wrist.is_none() && none.proprio.is_none());
        let both = Needs {
            wrist: true,
            proprio: true,
        };
        let paired = c.for_frame(both, 10 * SECOND + SECOND / 20, 0.1).unwrap();
        assert_eq!(paired.wrist, Some(&"wrist"));
        assert_eq!(paired.proprio.map(<[f64]>::len), Some(8));
    }

    #[test]
    fn missing_and_out_of_sync_companions_leave_the_frame_out() {
        let both = Needs {
            wrist: true,
            proprio: true,
        };
        let empty = Companions::<&str>::default();
        assert_eq!(
            empty.for_frame(both, 0, 0.1).unwrap_err(),
            CompanionError::Missing("wrist image")
        );
        let c = companions(10 * SECOND, 9 * SECOND);
        let err = c.for_frame(both, 10 * SECOND, 0.1).unwrap_err();
        assert!(
            matches!(err, CompanionError::OutOfSync { what: "proprio", skew, .. } if (skew - 1.0).abs() < 1e-9),
            "{err:?}"
        );
        // 0 checks no stamps.
        assert!(c.for_frame(both, 10 * SECOND, 0.0).is_ok());
    }
}
