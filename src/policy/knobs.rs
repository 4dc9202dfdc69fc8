//! What a knob is, apart from any front end: its name, what it does, the values it takes,
//! and a value neutral between a ROS parameter and a command-line flag. The table of the
//! cache knobs themselves is `cache_config`'s `cache_knobs!`.

use std::fmt;

use anyhow::{bail, Context, Result};

/// The numbers a knob takes; `ros2 param describe` shows them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Range {
    None,
    Float(f64, f64),
    Int(i64, i64),
}

impl Range {
    /// Refuses a value outside the range, naming the knob.
    pub fn check(&self, name: &str, value: f64) -> Result<()> {
        let (lo, hi) = match *self {
            Range::None => return Ok(()),
            Range::Float(lo, hi) => (lo, hi),
            Range::Int(lo, hi) => (lo as f64, hi as f64),
        };
        if !value.is_finite() || !(lo..=hi).contains(&value) {
            bail!("{name} {value} is outside [{lo}, {hi}]");
        }
        Ok(())
    }

    /// `in [lo, hi]: `, or nothing.
    fn prefix(&self) -> String {
        match *self {
            Range::None => String::new(),
            Range::Float(lo, hi) => format!("in [{lo}, {hi}]: "),
            Range::Int(lo, hi) => format!("in [{lo}, {hi}]: "),
        }
    }
}

/// The type of a knob's value, as the node declares it and the command line parses it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum KnobKind {
    Bool,
    Float,
    Int,
    /// One of these names.
    Choice(&'static [&'static str]),
    /// Comma-separated on the command line.
    IntList,
}

/// A knob's value in its kind.
#[derive(Debug, Clone, PartialEq)]
pub enum KnobValue {
    Bool(bool),
    Float(f64),
    Int(i64),
    Choice(String),
    IntList(Vec<i64>),
}

impl KnobValue {
    /// The number a range bounds, if the value is one.
    pub fn number(&self) -> Option<f64> {
        match *self {
            KnobValue::Float(x) => Some(x),
            KnobValue::Int(i) => Some(i as f64),
            _ => None,
        }
    }
}

impl fmt::Display for KnobValue {
    /// As a person writes it: an f32 knob's 0.65, not 0.6499999761581421.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            KnobValue::Bool(b) => write!(f, "{b}"),
            KnobValue::Float(x) if (*x as f32) as f64 == *x => write!(f, "{}", *x as f32),
            KnobValue::Float(x) => write!(f, "{x}"),
            KnobValue::Int(i) => write!(f, "{i}"),
            KnobValue::Choice(s) => f.write_str(s),
            KnobValue::IntList(l) => write!(f, "{l:?}"),
        }
    }
}

impl KnobKind {
    /// A command-line value in this kind.
    pub fn parse(&self, text: &str) -> Result<KnobValue> {
        let number = || format!("{text:?} is not a number");
        Ok(match self {
            KnobKind::Bool => KnobValue::Bool(
                text.parse()
                    .with_context(|| format!("{text:?} is not true or false"))?,
            ),
            KnobKind::Float => KnobValue::Float(text.parse().with_context(number)?),
            KnobKind::Int => KnobValue::Int(text.parse().with_context(number)?),
            KnobKind::Choice(_) => KnobValue::Choice(text.to_string()),
            KnobKind::IntList => KnobValue::IntList(
                text.split(',')
                    .map(str::trim)
                    .filter(|s| !s.is_empty())
                    .map(|s| {
                        s.parse()
                            .with_context(|| format!("{s:?} is not an integer"))
                    })
                    .collect::<Result<_>>()?,
            ),
        })
    }
}

/// A type a knob holds, and how it maps to its kind's value.
pub trait KnobType: Sized {
    const KIND: KnobKind;
    fn to_value(&self) -> KnobValue;
    /// From a value of [`Self::KIND`]; another kind is refused.
    fn from_value(value: &KnobValue) -> Result<Self>;
}

fn wrong_kind(value: &KnobValue, want: &str) -> anyhow::Error {
    anyhow::anyhow!("{value} is not {want}")
}

impl KnobType for bool {
    const KIND: KnobKind = KnobKind::Bool;
    fn to_value(&self) -> KnobValue {
        KnobValue::Bool(*self)
    }
    fn from_value(value: &KnobValue) -> Result<Self> {
        match *value {
            KnobValue::Bool(b) => Ok(b),
            ref other => Err(wrong_kind(other, "a bool")),
        }
    }
}

impl KnobType for f32 {
    const KIND: KnobKind = KnobKind::Float;
    fn to_value(&self) -> KnobValue {
        KnobValue::Float(f64::from(*self))
    }
    fn from_value(value: &KnobValue) -> Result<Self> {
        match value.number() {
            Some(x) => Ok(x as f32),
            None => Err(wrong_kind(value, "a number")),
        }
    }
}

impl KnobType for usize {
    const KIND: KnobKind = KnobKind::Int;
    fn to_value(&self) -> KnobValue {
        KnobValue::Int(*self as i64)
    }
    fn from_value(value: &KnobValue) -> Result<Self> {
        match *value {
            KnobValue::Int(i) => usize::try_from(i).map_err(|_| anyhow::anyhow!("{i} is negative")),
            ref other => Err(wrong_kind(other, "an integer")),
        }
    }
}

/// A layer, or -1 for the depth-scaled default.
impl KnobType for Option<usize> {
    const KIND: KnobKind = KnobKind::Int;
    fn to_value(&self) -> KnobValue {
        KnobValue::Int(self.map_or(-1, |l| l as i64))
    }
    fn from_value(value: &KnobValue) -> Result<Self> {
        match *value {
            KnobValue::Int(-1) => Ok(None),
            KnobValue::Int(i) => usize::try_from(i)
                .map(Some)
                .map_err(|_| anyhow::anyhow!("{i} is neither a layer nor -1")),
            ref other => Err(wrong_kind(other, "an integer")),
        }
    }
}

/// Layers from 1 on, or none for the depth-scaled default.
impl KnobType for Option<Vec<usize>> {
    const KIND: KnobKind = KnobKind::IntList;
    fn to_value(&self) -> KnobValue {
        KnobValue::IntList(self.iter().flatten().map(|&l| l as i64).collect())
    }
    fn from_value(value: &KnobValue) -> Result<Self> {
        let KnobValue::IntList(layers) = value else {
            return Err(wrong_kind(value, "a list of integers"));
        };
        if let Some(bad) = layers.iter().find(|&&l| l < 1) {
            bail!("reuse layer {bad} must be >= 1");
        }
        Ok((!layers.is_empty()).then(|| layers.iter().map(|&l| l as usize).collect()))
    }
}

/// A string enum made by `snake_case_from_str!` is a knob of its names.
macro_rules! choice_knob_type {
    ($($ty:ty),+) => {$(
        impl $crate::policy::knobs::KnobType for $ty {
            const KIND: $crate::policy::knobs::KnobKind =
                $crate::policy::knobs::KnobKind::Choice(<$ty>::NAMES);
            fn to_value(&self) -> $crate::policy::knobs::KnobValue {
                $crate::policy::knobs::KnobValue::Choice(self.as_str().into())
            }
            fn from_value(value: &$crate::policy::knobs::KnobValue) -> anyhow::Result<Self> {
                match value {
                    $crate::policy::knobs::KnobValue::Choice(name) => name.parse(),
                    other => anyhow::bail!("{other} is not one of {}", <$ty>::NAMES.join(", ")),
                }
            }
        }
    )+};
}
pub(crate) use choice_knob_type;

/// One knob: its name (the node's parameter, the CLI's `--flag`), what it does, its range
/// and kind. Its default is the configuration's, added to the help by the table.
pub struct Knob {
    pub name: &'static str,
    pub description: &'static str,
    pub range: Range,
    pub kind: KnobKind,
}

impl Knob {
    /// The help a user reads: range or choices, what it does, the defaults.
    pub fn help_with(&self, defaults: &str) -> String {
        let choices = match self.kind {
            KnobKind::Choice(names) => format!("{}: ", names.join(" | ")),
            _ => String::new(),
        };
        format!(
            "{}{choices}{} (default {defaults})",
            self.range.prefix(),
            self.description
        )
    }

    /// The command-line flag, `--margin-threshold`.
    pub fn flag(&self) -> String {
        self.name.replace('_', "-")
    }

    /// A value of this knob's kind, within its range.
    pub fn checked(&self, value: KnobValue) -> Result<KnobValue> {
        if let Some(x) = value.number() {
            self.range.check(self.name, x)?;
        }
        Ok(value)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn command_line_values_parse_in_their_kind() {
        assert_eq!(KnobKind::Float.parse("0.5").unwrap(), KnobValue::Float(0.5));
        assert_eq!(
            KnobKind::IntList.parse("1, 2").unwrap(),
            KnobValue::IntList(vec![1, 2])
        );
        assert!(KnobKind::Int.parse("x").is_err());
        assert!(KnobKind::Bool.parse("yes").is_err());
    }

    #[test]
    fn optional_layers_map_to_minus_one_and_to_empty() {
        assert_eq!(
            Option::<usize>::from_value(&KnobValue::Int(-1)).unwrap(),
            None
        );
        assert_eq!(None::<usize>.to_value(), KnobValue::Int(-1));
        let layers = Option::<Vec<usize>>::from_value(&KnobValue::IntList(vec![])).unwrap();
        assert_eq!(layers, None);
        let err = Option::<Vec<usize>>::from_value(&KnobValue::IntList(vec![0])).unwrap_err();
        assert!(err.to_string().contains("reuse layer 0"));
    }

    #[test]
    fn f32_values_show_as_written() {
        assert_eq!(0.65f32.to_value().to_string(), "0.65");
        assert_eq!(KnobValue::Float(0.1).to_string(), "0.1");
    }
}
