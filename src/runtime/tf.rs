//! The end-effector pose from a transform tree, as tf2 keeps one: the latest transform of
//! each link (parent -> child), static links forever, and a lookup that composes the chain
//! from one frame to another through their common ancestor. MoveIt stacks publish `/tf` and
//! `/tf_static`, not a pose topic.

use std::collections::HashMap;

use glam::{DQuat, DVec3};
use thiserror::Error;

use super::commands::Pose;

#[derive(Debug, Error, PartialEq)]
pub enum TfError {
    #[error("no transform reaches frame {0:?}")]
    Unknown(String),
    #[error("frames {0:?} and {1:?} are not in one tree")]
    Disconnected(String, String),
    #[error(
        "the transform {parent:?} -> {child:?} is {age_s:.3} s old, past tf_timeout {max_s} s"
    )]
    Stale {
        parent: String,
        child: String,
        age_s: f64,
        max_s: f64,
    },
}

/// A rigid transform: a point p in the child frame is `rotation * p + translation` in the
/// parent frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rigid {
    pub translation: DVec3,
    pub rotation: DQuat,
}

impl Rigid {
    const IDENTITY: Self = Self {
        translation: DVec3::ZERO,
        rotation: DQuat::IDENTITY,
    };

    /// `self` after `inner`: child-of-child to parent.
    fn then(&self, inner: &Rigid) -> Rigid {
        Rigid {
            translation: self.translation + self.rotation * inner.translation,
            rotation: (self.rotation * inner.rotation).normalize(),
        }
    }

    fn inverse(&self) -> Rigid {
        let rotation = self.rotation.inverse();
        Rigid {
            translation: -(rotation * self.translation),
            rotation,
        }
    }
}

#[derive(Debug, Clone)]
struct Link {
    parent: String,
    transform: Rigid,
    stamp_ns: i64,
    is_static: bool,
}

/// The latest transform of every link received.
#[derive(Debug, Clone, Default)]
pub struct TfTree {
    /// By child frame: each frame has one parent.
    links: HashMap<String, Link>,
}

/// tf2 names frames without a leading slash.
fn frame(name: &str) -> &str {
    name.strip_prefix('/').unwrap_or(name)
}

impl TfTree {
    pub fn insert(
        &mut self,
        parent: &str,
        child: &str,
        transform: Rigid,
        stamp_ns: i64,
        is_static: bool,
    ) {
        let link = Link {
            parent: frame(parent).to_string(),
            transform,
            stamp_ns,
            is_static,
        };
        self.links.insert(frame(child).to_string(), link);
    }

    /// `frame` in the root's coordinates, with the frames walked from it to the root; a
    /// dynamic link older than `max_age_ns` (0: no limit) at `now_ns` is refused.
    fn to_root(
        &self,
        from: &str,
        now_ns: i64,
        max_age_ns: i64,
    ) -> Result<Vec<(String, Rigid)>, TfError> {
        let mut chain = vec![(from.to_string(), Rigid::IDENTITY)];
        let mut at = from.to_string();
        let mut acc = Rigid::IDENTITY;
        while let Some(link) = self.links.get(&at) {
            if !link.is_static && max_age_ns > 0 && now_ns - link.stamp_ns > max_age_ns {
                return Err(TfError::Stale {
                    parent: link.parent.clone(),
                    child: at,
                    age_s: (now_ns - link.stamp_ns) as f64 * 1e-9,
                    max_s: max_age_ns as f64 * 1e-9,
                });
            }
            acc = link.transform.then(&acc);
            at = link.parent.clone();
            if chain.iter().any(|(f, _)| *f == at) {
                break; // A cycle in what was received: stop at the repeat.
            }
            chain.push((at.clone(), acc));
        }
        Ok(chain)
    }

    /// The pose of `child` in `base`'s frame, composed along the tree.
    pub fn lookup(
        &self,
        base: &str,
        child: &str,
        now_ns: i64,
        max_age_ns: i64,
    ) -> Result<Pose, TfError> {
        let (base, child) = (frame(base), frame(child));
        for name in [base, child] {
            let known =
                self.links.contains_key(name) || self.links.values().any(|l| l.parent == name);
            if !known {
                return Err(TfError::Unknown(name.to_string()));
            }
        }
        let up_from_child = self.to_root(child, now_ns, max_age_ns)?;
        let up_from_base = self.to_root(base, now_ns, max_age_ns)?;
        // The first frame on the base's way up that the child's way up also passes.
        let (ancestor, base_in_ancestor) = up_from_base
            .iter()
            .find(|(f, _)| up_from_child.iter().any(|(g, _)| g == f))
            .ok_or_else(|| TfError::Disconnected(base.to_string(), child.to_string()))?;
        let child_in_ancestor = up_from_child
            .iter()
            .find(|(g, _)| g == ancestor)
            .map(|(_, t)| *t)
            .expect("the ancestor is on the child's way up");
        let pose = base_in_ancestor.inverse().then(&child_in_ancestor);
        let q = pose.rotation;
        Ok(Pose {
            position: pose.translation.to_array(),
            orientation: [q.x, q.y, q.z, q.w],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rigid(t: [f64; 3], yaw: f64) -> Rigid {
        Rigid {
            translation: DVec3::from_array(t),
            rotation: DQuat::from_rotation_z(yaw),
        }
    }

    /// world -> base (static, 1 m up), base -> link1 (dynamic, turned 90 degrees), link1 ->
    /// tool (static, 0.5 m along link1's x), and a camera on the world.
    fn tree(now_ns: i64) -> TfTree {
        let mut t = TfTree::default();
        t.insert("world", "base", rigid([0.0, 0.0, 1.0], 0.0), 0, true);
        t.insert(
            "base",
            "link1",
            rigid([0.2, 0.0, 0.0], std::f64::consts::FRAC_PI_2),
            now_ns,
            false,
        );
        t.insert("/link1", "tool", rigid([0.5, 0.0, 0.0], 0.0), 0, true);
        t.insert(
            "world",
            "camera",
            rigid([1.0, 1.0, 1.0], 0.0),
            now_ns,
            false,
        );
        t
    }

    fn close(a: [f64; 3], b: [f64; 3]) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12)
    }

    #[test]
    fn the_chain_down_the_tree_is_composed() {
        let p = tree(100).lookup("base", "tool", 100, 0).unwrap();
        // link1's x points along base's y: the tool sits 0.5 m along y from link1.
        assert!(close(p.position, [0.2, 0.5, 0.0]), "{p:?}");
        let q = DQuat::from_array(p.orientation);
        assert!((q * DVec3::X - DVec3::Y).length() < 1e-12);
    }

    #[test]
    fn across_branches_through_the_common_ancestor() {
        let p = tree(100).lookup("camera", "tool", 100, 0).unwrap();
        // The tool in world: (0.2, 0.5, 1.0); the camera at (1, 1, 1), not turned.
        assert!(close(p.position, [-0.8, -0.5, 0.0]), "{p:?}");
    }

    #[test]
    fn stale_unknown_and_disconnected_frames_are_refused() {
        let second = 1_000_000_000;
        let t = tree(0);
        assert!(matches!(
            t.lookup("base", "tool", 2 * second, second),
            Err(TfError::Stale { .. })
        ));
        assert!(
            t.lookup("base", "tool", 2 * second, 0).is_ok(),
            "0: no limit"
        );
        assert_eq!(
            t.lookup("base", "gripper", 0, 0),
            Err(TfError::Unknown("gripper".into()))
        );
        let mut apart = t.clone();
        apart.insert("map", "odom", rigid([0.0; 3], 0.0), 0, true);
        assert!(matches!(
            apart.lookup("odom", "tool", 0, 0),
            Err(TfError::Disconnected(..))
        ));
        // Static links never go stale.
        assert!(t.lookup("world", "base", i64::MAX / 2, 1).is_ok());
    }
}
