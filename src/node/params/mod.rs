//! The node's parameters: names, descriptions, ranges, defaults, and the typed settings
//! they make. Every value, from the command line or from `ros2 param set`, goes through
//! [`Settings::apply`], so a bad one is refused with a reason and the old one stays. The
//! node's own parameters, and the action guard's, are declared once, in the table in
//! `specs` (`node_params!`): the settings fields, their defaults and parsing, the specs,
//! and gvla's guard flags come from its rows.

use ros2_client::ParameterValue;

use crate::policy::cache_config as knob;
pub use crate::policy::cache_config::Range;
use crate::runtime::commands::GripperState;
use crate::runtime::{GuardConfig, Workspace};

mod guard;
mod parse;
mod rules;
mod specs;
mod table;

pub use guard::GuardFlag;
pub use specs::{
    changeable, parameter, spec, specs, CommandSettings, GuardValues, Settings, Spec, When,
    DEFAULT_MAX_IMAGE_PIXELS, GUARD,
};

impl Default for CommandSettings {
    /// The command parameters' declared defaults.
    fn default() -> Self {
        Settings::default().commands
    }
}

impl CommandSettings {
    /// The gripper's position and effort for a GripperCommand goal.
    pub fn gripper_goal(&self, state: GripperState) -> (f64, f64) {
        let position = match state {
            GripperState::Open => self.gripper_open_position,
            GripperState::Closed => self.gripper_closed_position,
        };
        (position, self.gripper_max_effort)
    }
}

/// A double as a person writes it: the shortest text that reads back the same, and an f32
/// knob echoed as a double (0.8500000238418579) as the f32 it is (0.85).
fn shown_double(v: f64) -> String {
    let narrow = v as f32;
    if narrow as f64 == v {
        format!("{narrow:?}")
    } else {
        format!("{v:?}")
    }
}

/// A parameter's value as YAML or `ros2 param set` would write it.
pub fn shown(v: &ParameterValue) -> String {
    fn list<T>(items: &[T], show: impl Fn(&T) -> String) -> String {
        format!(
            "[{}]",
            items.iter().map(show).collect::<Vec<_>>().join(", ")
        )
    }
    match v {
        ParameterValue::NotSet => "(not set)".into(),
        ParameterValue::Boolean(b) => b.to_string(),
        ParameterValue::Integer(i) => i.to_string(),
        ParameterValue::Double(d) => shown_double(*d),
        ParameterValue::String(s) if s.is_empty() => "\"\"".into(),
        ParameterValue::String(s) => s.clone(),
        ParameterValue::ByteArray(b) => list(b, u8::to_string),
        ParameterValue::BooleanArray(b) => list(b, bool::to_string),
        ParameterValue::IntegerArray(i) => list(i, i64::to_string),
        ParameterValue::DoubleArray(d) => list(d, |d| shown_double(*d)),
        ParameterValue::StringArray(s) => list(s, String::clone),
    }
}

/// `{what}_min` (or `_low`) no greater than its upper bound, axis by axis.
fn ordered<const N: usize>(
    what: &str,
    low: Option<[f64; N]>,
    high: Option<[f64; N]>,
) -> Result<(), String> {
    let (Some(lo), Some(hi)) = (low, high) else {
        return Ok(());
    };
    let (l, h) = if what == "action" {
        ("low", "high")
    } else {
        ("min", "max")
    };
    match (0..N).find(|&i| lo[i] > hi[i]) {
        Some(i) => Err(format!(
            "{what}_{l}[{i}] {} is above {what}_{h}[{i}] {}",
            lo[i], hi[i]
        )),
        None => Ok(()),
    }
}

impl Settings {
    /// Checks one value and applies it; on error nothing changes.
    pub fn apply(&mut self, name: &str, value: &ParameterValue) -> Result<(), String> {
        let mut next = self.clone();
        next.apply_unchecked(name, value)?;
        ordered("action", next.action_low, next.action_high)?;
        let c = &next.commands;
        ordered("workspace", c.workspace_min, c.workspace_max)?;
        match next.depth {
            Some(depth) => next.cache.validate(depth).map(|_| ()),
            None => next.cache.check_ranges(),
        }
        .map_err(|e| e.to_string())?;
        *self = next;
        Ok(())
    }

    fn apply_unchecked(&mut self, name: &str, v: &ParameterValue) -> Result<(), String> {
        match knob::KNOBS.iter().find(|k| k.name == name) {
            Some(knob) => {
                let value = parse::knob_value(knob, v)?;
                self.cache.set(name, &value).map_err(|e| format!("{e:#}"))
            }
            None => self.apply_own(name, v),
        }
    }

    /// One control tick, when `control_rate` sets one.
    pub fn control_period(&self) -> Option<std::time::Duration> {
        (self.control_rate > 0.0)
            .then(|| std::time::Duration::from_secs_f64(1.0 / self.control_rate))
    }

    /// The runtime's action guard, as these settings configure it.
    pub fn guard_config(&self) -> GuardConfig {
        let c = &self.commands;
        let workspace = c
            .workspace_min
            .zip(c.workspace_max)
            .map(|(min, max)| Workspace { min, max });
        self.guard_values().config(workspace)
    }
}

/// A start-up value in the declared type: ROS tools write `1` for a double, `[]` for any
/// list; the declared type wins where that loses nothing.
pub fn coerce(declared: &ParameterValue, value: ParameterValue) -> ParameterValue {
    match (declared, value) {
        (ParameterValue::Double(_), ParameterValue::Integer(i)) => ParameterValue::Double(i as f64),
        (ParameterValue::DoubleArray(_), ParameterValue::IntegerArray(v)) => {
            ParameterValue::DoubleArray(v.into_iter().map(|i| i as f64).collect())
        }
        (ParameterValue::DoubleArray(_), ParameterValue::StringArray(v)) if v.is_empty() => {
            ParameterValue::DoubleArray(vec![])
        }
        (ParameterValue::IntegerArray(_), ParameterValue::StringArray(v)) if v.is_empty() => {
            ParameterValue::IntegerArray(vec![])
        }
        (_, value) => value,
    }
}

#[cfg(test)]
mod tests;
