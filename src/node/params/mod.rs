//! The node's parameters: names, descriptions, ranges, defaults, and the typed settings
//! they make. Every value, from the command line or from `ros2 param set`, goes through
//! [`Settings::apply`], so a bad one is refused with a reason and the old one stays.

use std::path::PathBuf;

use candle_core::DType;
use ros2_client::ParameterValue;

use crate::action::ACTION_DIM;
use crate::model::LlmQuant;
pub use crate::policy::cache_config::Range;
use crate::policy::cache_config::{self as knob, Knob, KnobKind, KnobValue};
use crate::policy::CacheConfig;
use crate::preprocess::{ImagePipeline, Preprocessing};
use crate::runtime::commands::{GripperConvention, GripperState, TwistScale};
use crate::runtime::device::{parse_dtype, ComputeDevice};
use crate::runtime::{GuardConfig, Violation, Workspace};

mod specs;

pub use specs::{changeable, parameter, spec, specs, Spec, When, DEFAULT_MAX_IMAGE_PIXELS};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reliability {
    BestEffort,
    Reliable,
}

/// Everything the parameters decide, typed.
#[derive(Debug, Clone)]
pub struct Settings {
    pub cache: CacheConfig,
    pub checkpoint: Option<PathBuf>,
    pub unnorm_key: Option<String>,
    /// `None`: the device's default (f32 on the CPU, bf16 on a GPU).
    pub dtype: Option<DType>,
    pub device: ComputeDevice,
    pub quantize: Option<LlmQuant>,
    /// 0: one per physical core.
    pub num_threads: usize,
    pub preprocessing: Preprocessing,
    pub stale_image_timeout: f64,
    /// The end-effector pose from TF: `ee_frame` in `base_frame` (both set), else from
    /// /vla/ee_pose.
    pub base_frame: String,
    pub ee_frame: String,
    /// Seconds a dynamic transform stays usable; 0: no limit.
    pub tf_timeout: f64,
    /// Hz; 0: frame-driven.
    pub control_rate: f64,
    /// Actions left of a chunk when the next is planned; 0: when it runs out.
    pub replan_remaining: usize,
    pub max_sync_skew: f64,
    pub action_low: Option<[f64; ACTION_DIM]>,
    pub action_high: Option<[f64; ACTION_DIM]>,
    pub commands: CommandSettings,
    /// Staleness by ROS time from /clock.
    pub use_sim_time: bool,
    pub max_image_pixels: u64,
    /// `~/cache_overlay`'s pixels a side per frame pixel.
    pub overlay_scale: u32,
    pub image_reliability: Reliability,
    pub image_depth: usize,
    pub instruction_reliability: Reliability,
    pub instruction_transient_local: bool,
    /// LLM depth, once a model is loaded: layer parameters are checked against it.
    pub depth: Option<usize>,
    /// The robots one process serves, as absolute namespaces (`/arm_a`); empty: one robot
    /// on the global topics.
    pub robots: Vec<String>,
}

/// What the node sends a controller, and the interlocks in front of it.
#[derive(Debug, Clone, Default)]
pub struct CommandSettings {
    pub enable_output: bool,
    pub action_scale: f64,
    pub limit_violation: Violation,
    pub workspace_min: Option<[f64; 3]>,
    pub workspace_max: Option<[f64; 3]>,
    /// Seconds; 0: none.
    pub watchdog_timeout: f64,
    pub twist_output: bool,
    pub frame_id: String,
    pub twist_scale: TwistScale,
    pub pose_output: bool,
    pub gripper_output: bool,
    pub gripper_action: bool,
    pub gripper_convention: GripperConvention,
    pub gripper_threshold: f64,
    pub gripper_hysteresis: f64,
    pub gripper_open_position: f64,
    pub gripper_closed_position: f64,
    pub gripper_max_effort: f64,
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

fn type_name(v: &ParameterValue) -> &'static str {
    match v {
        ParameterValue::NotSet => "not set",
        ParameterValue::Boolean(_) => "bool",
        ParameterValue::Integer(_) => "integer",
        ParameterValue::Double(_) => "double",
        ParameterValue::String(_) => "string",
        ParameterValue::ByteArray(_) => "byte array",
        ParameterValue::BooleanArray(_) => "bool array",
        ParameterValue::IntegerArray(_) => "integer array",
        ParameterValue::DoubleArray(_) => "double array",
        ParameterValue::StringArray(_) => "string array",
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

fn wrong_type(name: &str, want: &str, got: &ParameterValue) -> String {
    format!("{name} must be a {want}, got a {}", type_name(got))
}

fn double(name: &str, v: &ParameterValue, lo: f64, hi: f64) -> Result<f64, String> {
    match v {
        ParameterValue::Double(d) if d.is_finite() && (lo..=hi).contains(d) => Ok(*d),
        ParameterValue::Double(d) => Err(format!("{name} {d} is outside [{lo}, {hi}]")),
        other => Err(wrong_type(name, "double", other)),
    }
}

fn integer(name: &str, v: &ParameterValue, lo: i64, hi: i64) -> Result<i64, String> {
    match v {
        ParameterValue::Integer(i) if (lo..=hi).contains(i) => Ok(*i),
        ParameterValue::Integer(i) => Err(format!("{name} {i} is outside [{lo}, {hi}]")),
        other => Err(wrong_type(name, "integer", other)),
    }
}

/// A double within the range its spec declares.
fn float(name: &str, v: &ParameterValue) -> Result<f64, String> {
    match spec(name).map(|s| s.range) {
        Some(Range::Float(lo, hi)) => double(name, v, lo, hi),
        _ => Err(format!("{name} has no float range")),
    }
}

/// An integer within the range its spec declares.
fn int(name: &str, v: &ParameterValue) -> Result<i64, String> {
    match spec(name).map(|s| s.range) {
        Some(Range::Int(lo, hi)) => integer(name, v, lo, hi),
        _ => Err(format!("{name} has no integer range")),
    }
}

fn boolean(name: &str, v: &ParameterValue) -> Result<bool, String> {
    match v {
        ParameterValue::Boolean(b) => Ok(*b),
        other => Err(wrong_type(name, "bool", other)),
    }
}

/// A parameter as the value of a cache knob, in the knob's kind and range.
fn knob_value(knob: &Knob, v: &ParameterValue) -> Result<KnobValue, String> {
    let name = knob.name;
    let value = match (knob.kind, v) {
        (KnobKind::Bool, _) => KnobValue::Bool(boolean(name, v)?),
        (KnobKind::Float, ParameterValue::Double(x)) => KnobValue::Float(*x),
        (KnobKind::Float, other) => return Err(wrong_type(name, "double", other)),
        (KnobKind::Int, ParameterValue::Integer(i)) => KnobValue::Int(*i),
        (KnobKind::Int, other) => return Err(wrong_type(name, "integer", other)),
        (KnobKind::Choice(_), _) => KnobValue::Choice(string(name, v)?.to_string()),
        (KnobKind::IntList, ParameterValue::IntegerArray(l)) => KnobValue::IntList(l.clone()),
        // An empty YAML list carries no type.
        (KnobKind::IntList, ParameterValue::StringArray(s)) if s.is_empty() => {
            KnobValue::IntList(vec![])
        }
        (KnobKind::IntList, other) => return Err(wrong_type(name, "integer array", other)),
    };
    knob.checked(value).map_err(|e| e.to_string())
}

/// A string naming one of a knob's modes.
fn parsed<T: std::str::FromStr<Err = anyhow::Error>>(
    name: &str,
    v: &ParameterValue,
) -> Result<T, String> {
    string(name, v)?
        .parse()
        .map_err(|e: anyhow::Error| format!("{name}: {e}"))
}

fn string<'a>(name: &str, v: &'a ParameterValue) -> Result<&'a str, String> {
    match v {
        ParameterValue::String(s) => Ok(s),
        other => Err(wrong_type(name, "string", other)),
    }
}

/// Robot namespaces: ROS name tokens (a letter or `_` first, then letters, digits, `_`),
/// nested with `/`, each once; as absolute namespaces.
fn robot_namespaces(name: &str, v: &ParameterValue) -> Result<Vec<String>, String> {
    let list = match v {
        ParameterValue::StringArray(list) => list,
        other => return Err(wrong_type(name, "string array", other)),
    };
    let mut robots = Vec::with_capacity(list.len());
    for robot in list {
        let trimmed = robot.trim_matches('/');
        let valid_token = |t: &str| {
            t.chars()
                .next()
                .is_some_and(|c| c.is_ascii_alphabetic() || c == '_')
                && t.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
        };
        if trimmed.is_empty() || !trimmed.split('/').all(valid_token) {
            return Err(format!(
                "{name}: {robot:?} is not a namespace (letters, digits and _, nested with /)"
            ));
        }
        let namespace = format!("/{trimmed}");
        if robots.contains(&namespace) {
            return Err(format!("{name}: {namespace} is listed twice"));
        }
        robots.push(namespace);
    }
    Ok(robots)
}

fn reliability(name: &str, v: &ParameterValue) -> Result<Reliability, String> {
    match string(name, v)? {
        "best_effort" => Ok(Reliability::BestEffort),
        "reliable" => Ok(Reliability::Reliable),
        other => Err(format!("{name} {other:?} is not best_effort or reliable")),
    }
}

fn bounds(name: &str, v: &ParameterValue) -> Result<Option<[f64; ACTION_DIM]>, String> {
    values(name, v, "x, y, z, roll, pitch, yaw, gripper")
}

fn xyz(name: &str, v: &ParameterValue) -> Result<Option<[f64; 3]>, String> {
    values(name, v, "x, y, z")
}

/// `N` finite numbers, or none.
fn values<const N: usize>(
    name: &str,
    v: &ParameterValue,
    axes: &str,
) -> Result<Option<[f64; N]>, String> {
    let values: Vec<f64> = match v {
        ParameterValue::DoubleArray(d) => d.clone(),
        ParameterValue::IntegerArray(i) => i.iter().map(|&x| x as f64).collect(),
        // An empty YAML list carries no type.
        ParameterValue::StringArray(s) if s.is_empty() => vec![],
        other => return Err(wrong_type(name, "double array", other)),
    };
    if values.is_empty() {
        return Ok(None);
    }
    let values: [f64; N] = values.try_into().map_err(|v: Vec<f64>| {
        format!(
            "{name} must hold {N} values ({axes}) or none, got {}",
            v.len()
        )
    })?;
    if values.iter().any(|x| !x.is_finite()) {
        return Err(format!("{name} must hold finite numbers"));
    }
    Ok(Some(values))
}

impl Default for Settings {
    fn default() -> Self {
        let mut s = Self {
            cache: CacheConfig::default(),
            checkpoint: None,
            unnorm_key: None,
            dtype: None,
            device: ComputeDevice::Cpu,
            quantize: None,
            num_threads: 0,
            preprocessing: Preprocessing::default(),
            stale_image_timeout: 0.0,
            base_frame: String::new(),
            ee_frame: String::new(),
            tf_timeout: 0.0,
            control_rate: 0.0,
            replan_remaining: 0,
            max_sync_skew: 0.0,
            action_low: None,
            action_high: None,
            commands: CommandSettings::default(),
            use_sim_time: false,
            max_image_pixels: 0,
            overlay_scale: 2,
            image_reliability: Reliability::BestEffort,
            image_depth: 1,
            instruction_reliability: Reliability::Reliable,
            instruction_transient_local: false,
            depth: None,
            robots: Vec::new(),
        };
        for spec in specs() {
            s.apply(spec.name, &spec.default)
                .unwrap_or_else(|e| panic!("default of {}: {e}", spec.name));
        }
        s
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
        if let Some(knob) = knob::KNOBS.iter().find(|k| k.name == name) {
            let value = knob_value(knob, v)?;
            return self.cache.set(name, &value).map_err(|e| format!("{e:#}"));
        }
        match name {
            "checkpoint" => {
                let s = string(name, v)?;
                self.checkpoint = (!s.is_empty()).then(|| PathBuf::from(s));
            }
            "unnorm_key" => {
                let s = string(name, v)?;
                self.unnorm_key = (!s.is_empty()).then(|| s.to_string());
            }
            "dtype" => {
                self.dtype = parse_dtype(string(name, v)?).map_err(|e| format!("{name}: {e}"))?
            }
            "device" => {
                self.device = string(name, v)?
                    .parse::<ComputeDevice>()
                    .map_err(|e| format!("{name}: {e}"))?
            }
            "quantize" => {
                self.quantize = match string(name, v)? {
                    "none" => None,
                    other => Some(
                        other
                            .parse::<LlmQuant>()
                            .map_err(|e| format!("{name}: {e}"))?,
                    ),
                }
            }
            "num_threads" => self.num_threads = int(name, v)? as usize,
            "robots" => self.robots = robot_namespaces(name, v)?,
            "image_pipeline" => {
                self.preprocessing.pipeline = string(name, v)?
                    .parse::<ImagePipeline>()
                    .map_err(|e| format!("{name}: {e}"))?
            }
            "center_crop" => self.preprocessing.center_crop = boolean(name, v)?,
            "stale_image_timeout" => self.stale_image_timeout = float(name, v)?,
            "base_frame" => self.base_frame = string(name, v)?.to_string(),
            "ee_frame" => self.ee_frame = string(name, v)?.to_string(),
            "tf_timeout" => self.tf_timeout = float(name, v)?,
            "control_rate" => self.control_rate = float(name, v)?,
            "replan_remaining" => self.replan_remaining = int(name, v)? as usize,
            "max_sync_skew" => self.max_sync_skew = float(name, v)?,
            "action_low" => self.action_low = bounds(name, v)?,
            "action_high" => self.action_high = bounds(name, v)?,
            "use_sim_time" => self.use_sim_time = boolean(name, v)?,
            _ if name.starts_with("gripper_") || COMMAND_PARAMETERS.contains(&name) => {
                self.commands.apply(name, v)?
            }
            "max_image_pixels" => self.max_image_pixels = int(name, v)? as u64,
            "overlay_scale" => self.overlay_scale = int(name, v)? as u32,
            "image_qos_reliability" => self.image_reliability = reliability(name, v)?,
            "image_qos_depth" => self.image_depth = int(name, v)? as usize,
            "instruction_qos_reliability" => self.instruction_reliability = reliability(name, v)?,
            "instruction_qos_durability" => {
                self.instruction_transient_local = match string(name, v)? {
                    "volatile" => false,
                    "transient_local" => true,
                    other => {
                        return Err(format!(
                            "{name} {other:?} is not volatile or transient_local"
                        ))
                    }
                }
            }
            other => return Err(format!("unknown parameter {other:?}")),
        }
        Ok(())
    }

    /// One control tick, when `control_rate` sets one.
    pub fn control_period(&self) -> Option<std::time::Duration> {
        (self.control_rate > 0.0)
            .then(|| std::time::Duration::from_secs_f64(1.0 / self.control_rate))
    }

    /// The runtime's action guard, as these settings configure it.
    pub fn guard_config(&self) -> GuardConfig {
        GuardConfig {
            action_dim: ACTION_DIM,
            low: self.action_low.map(Vec::from),
            high: self.action_high.map(Vec::from),
            stale_timeout: self.stale_image_timeout,
            action_scale: self.commands.action_scale,
            on_violation: self.commands.limit_violation,
            workspace: self
                .commands
                .workspace_min
                .zip(self.commands.workspace_max)
                .map(|(min, max)| Workspace { min, max }),
        }
    }
}

/// The command parameters not named `gripper_*`.
const COMMAND_PARAMETERS: [&str; 11] = [
    "enable_output",
    "action_scale",
    "limit_violation",
    "workspace_min",
    "workspace_max",
    "watchdog_timeout",
    "twist_output",
    "twist_frame_id",
    "linear_scale",
    "angular_scale",
    "pose_output",
];

impl CommandSettings {
    fn apply(&mut self, name: &str, v: &ParameterValue) -> Result<(), String> {
        match name {
            "enable_output" => self.enable_output = boolean(name, v)?,
            "action_scale" => self.action_scale = float(name, v)?,
            "limit_violation" => self.limit_violation = parsed(name, v)?,
            "workspace_min" => self.workspace_min = xyz(name, v)?,
            "workspace_max" => self.workspace_max = xyz(name, v)?,
            "watchdog_timeout" => self.watchdog_timeout = float(name, v)?,
            "twist_output" => self.twist_output = boolean(name, v)?,
            "twist_frame_id" => self.frame_id = string(name, v)?.to_string(),
            "linear_scale" => self.twist_scale.linear = scale(name, v)?,
            "angular_scale" => self.twist_scale.angular = scale(name, v)?,
            "pose_output" => self.pose_output = boolean(name, v)?,
            "gripper_output" => self.gripper_output = boolean(name, v)?,
            "gripper_action" => self.gripper_action = boolean(name, v)?,
            "gripper_convention" => self.gripper_convention = parsed(name, v)?,
            "gripper_threshold" => self.gripper_threshold = float(name, v)?,
            "gripper_hysteresis" => self.gripper_hysteresis = float(name, v)?,
            "gripper_open_position" => self.gripper_open_position = float(name, v)?,
            "gripper_closed_position" => self.gripper_closed_position = float(name, v)?,
            "gripper_max_effort" => self.gripper_max_effort = float(name, v)?,
            other => return Err(format!("unknown parameter {other:?}")),
        }
        Ok(())
    }
}

/// Three per-axis factors (none is not an option: 1 is no scaling).
fn scale(name: &str, v: &ParameterValue) -> Result<[f64; 3], String> {
    xyz(name, v)?.ok_or_else(|| format!("{name} must hold 3 values (x, y, z)"))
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
