//! A parameter's value as a setting, or why it is not one: the parsers the table's rows
//! name, each `(name, range, value)`, and the cache knobs' values.

use candle_core::DType;
use ros2_client::ParameterValue;

use super::Range;
use crate::action::ACTION_DIM;
use crate::model::LlmQuant;
use crate::node::ros::entities::Reliability;
use crate::policy::cache_config::{Knob, KnobKind, KnobValue};
use crate::runtime::device::parse_dtype;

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

/// A double within the row's range.
pub fn float(name: &str, range: Range, v: &ParameterValue) -> Result<f64, String> {
    match range {
        Range::Float(lo, hi) => double(name, v, lo, hi),
        _ => Err(format!("{name} has no float range")),
    }
}

/// An integer within the row's range, as the field's integer type.
pub fn int<T: TryFrom<i64>>(name: &str, range: Range, v: &ParameterValue) -> Result<T, String> {
    let i = match range {
        Range::Int(lo, hi) => integer(name, v, lo, hi)?,
        _ => return Err(format!("{name} has no integer range")),
    };
    T::try_from(i).map_err(|_| format!("{name} {i} does not fit its setting"))
}

pub fn boolean(name: &str, _: Range, v: &ParameterValue) -> Result<bool, String> {
    match v {
        ParameterValue::Boolean(b) => Ok(*b),
        other => Err(wrong_type(name, "bool", other)),
    }
}

fn string<'a>(name: &str, v: &'a ParameterValue) -> Result<&'a str, String> {
    match v {
        ParameterValue::String(s) => Ok(s),
        other => Err(wrong_type(name, "string", other)),
    }
}

pub fn text(name: &str, _: Range, v: &ParameterValue) -> Result<String, String> {
    string(name, v).map(str::to_string)
}

/// A string, none when empty.
pub fn unless_empty<T: From<String>>(
    name: &str,
    _: Range,
    v: &ParameterValue,
) -> Result<Option<T>, String> {
    let s = string(name, v)?;
    Ok((!s.is_empty()).then(|| T::from(s.to_string())))
}

/// A string naming one of a setting's values.
pub fn parsed<T: std::str::FromStr<Err = anyhow::Error>>(
    name: &str,
    _: Range,
    v: &ParameterValue,
) -> Result<T, String> {
    string(name, v)?
        .parse()
        .map_err(|e: anyhow::Error| format!("{name}: {e}"))
}

/// A dtype, or none for `auto`.
pub fn dtype(name: &str, _: Range, v: &ParameterValue) -> Result<Option<DType>, String> {
    parse_dtype(string(name, v)?).map_err(|e| format!("{name}: {e}"))
}

/// A block format, or none for `none`.
pub fn quantization(
    name: &str,
    range: Range,
    v: &ParameterValue,
) -> Result<Option<LlmQuant>, String> {
    match string(name, v)? {
        "none" => Ok(None),
        _ => parsed(name, range, v).map(Some),
    }
}

/// Robot namespaces: ROS name tokens (a letter or `_` first, then letters, digits, `_`),
/// nested with `/`, each once; as absolute namespaces.
pub fn robot_namespaces(name: &str, _: Range, v: &ParameterValue) -> Result<Vec<String>, String> {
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

pub fn reliability(name: &str, _: Range, v: &ParameterValue) -> Result<Reliability, String> {
    match string(name, v)? {
        "best_effort" => Ok(Reliability::BestEffort),
        "reliable" => Ok(Reliability::Reliable),
        other => Err(format!("{name} {other:?} is not best_effort or reliable")),
    }
}

/// Whether the durability is transient local (or volatile).
pub fn transient_local(name: &str, _: Range, v: &ParameterValue) -> Result<bool, String> {
    match string(name, v)? {
        "volatile" => Ok(false),
        "transient_local" => Ok(true),
        other => Err(format!(
            "{name} {other:?} is not volatile or transient_local"
        )),
    }
}

pub fn bounds(
    name: &str,
    _: Range,
    v: &ParameterValue,
) -> Result<Option<[f64; ACTION_DIM]>, String> {
    values(name, v, "x, y, z, roll, pitch, yaw, gripper")
}

pub fn xyz(name: &str, _: Range, v: &ParameterValue) -> Result<Option<[f64; 3]>, String> {
    values(name, v, "x, y, z")
}

/// Three per-axis factors (none is not an option: 1 is no scaling).
pub fn scale(name: &str, range: Range, v: &ParameterValue) -> Result<[f64; 3], String> {
    xyz(name, range, v)?.ok_or_else(|| format!("{name} must hold 3 values (x, y, z)"))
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

/// A parameter as the value of a cache knob, in the knob's kind and range.
pub fn knob_value(knob: &Knob, v: &ParameterValue) -> Result<KnobValue, String> {
    let name = knob.name;
    let value = match (knob.kind, v) {
        (KnobKind::Bool, _) => KnobValue::Bool(boolean(name, Range::None, v)?),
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

/// A command-line value as a parameter of the type `declared` is: a number, a string, or
/// comma-separated numbers.
pub fn from_text(declared: &ParameterValue, text: &str) -> Result<ParameterValue, String> {
    let number = |s: &str| {
        s.trim()
            .parse::<f64>()
            .map_err(|_| format!("{s:?} is not a number"))
    };
    Ok(match declared {
        ParameterValue::Double(_) => ParameterValue::Double(number(text)?),
        ParameterValue::String(_) => ParameterValue::String(text.to_string()),
        ParameterValue::DoubleArray(_) => ParameterValue::DoubleArray(
            text.split(',')
                .filter(|s| !s.trim().is_empty())
                .map(number)
                .collect::<Result<_, _>>()?,
        ),
        other => return Err(format!("no flag takes a {}", type_name(other))),
    })
}
