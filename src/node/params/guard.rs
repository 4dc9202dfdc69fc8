//! The action guard's knobs as `gvla replay` and `gvla sim eval` take them: the rows of the
//! node's table with a `gvla` default and range ([`super::GUARD`]), so the flags have the
//! node's names, descriptions and parsing.

use ros2_client::ParameterValue;

use super::parse::from_text;
use super::specs::{described, spec};
use super::{GuardValues, Range};
use crate::action::ACTION_DIM;
use crate::runtime::{GuardConfig, Workspace};

/// A guard knob as a flag: `--name`, gvla's default and range.
pub struct GuardFlag {
    pub name: &'static str,
    /// With `{range}` where the range is told.
    pub description: &'static str,
    pub range: Range,
    pub default: fn() -> ParameterValue,
}

/// A flag's value as it is typed.
fn typed(value: &ParameterValue) -> String {
    match value {
        ParameterValue::DoubleArray(v) if v.is_empty() => "none".into(),
        ParameterValue::DoubleArray(v) => {
            v.iter().map(f64::to_string).collect::<Vec<_>>().join(",")
        }
        ParameterValue::Double(x) => x.to_string(),
        ParameterValue::String(s) => s.clone(),
        other => super::shown(other),
    }
}

impl GuardFlag {
    /// `--stale-image-timeout`, without the dashes.
    pub fn flag(&self) -> String {
        self.name.replace('_', "-")
    }

    /// Comma-separated values.
    pub fn is_list(&self) -> bool {
        matches!((self.default)(), ParameterValue::DoubleArray(_))
    }

    /// The node's description in gvla's range, the defaults, and the parameter it is.
    pub fn help(&self) -> String {
        let (gvla, node) = ((self.default)(), &spec(self.name).expect("a row").default);
        let list = if self.is_list() {
            "comma-separated, "
        } else {
            ""
        };
        let node_default = if gvla == *node {
            String::new()
        } else {
            format!(", whose default is {}", typed(node))
        };
        format!(
            "{} (default {}; {list}as the node's {}{node_default})",
            described(self.description, self.range),
            typed(&gvla),
            self.name,
        )
    }

    /// A flag's text as the parameter's value, refused as the node refuses it (in gvla's
    /// range).
    pub fn value(&self, text: &str) -> Result<ParameterValue, String> {
        let value = from_text(&(self.default)(), text)?;
        GuardValues::gvla_default().set(self.name, &value)?;
        Ok(value)
    }
}

impl GuardValues {
    /// The checks across knobs the node makes too: `action_low` no greater than
    /// `action_high`, axis by axis.
    pub fn check(&self) -> Result<(), String> {
        super::ordered("action", self.action_low, self.action_high)
    }

    /// The runtime's guard, with the workspace box (the node's; gvla has none).
    pub fn config(&self, workspace: Option<Workspace>) -> GuardConfig {
        GuardConfig {
            action_dim: ACTION_DIM,
            low: self.action_low.map(Vec::from),
            high: self.action_high.map(Vec::from),
            stale_timeout: self.stale_image_timeout,
            action_scale: self.action_scale,
            on_violation: self.limit_violation,
            workspace,
        }
    }
}
