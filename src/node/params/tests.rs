//! The parameters' parsing, validation and the settings they make.

use super::*;
use crate::model::LlmQuant;
use crate::node::ros::entities::Reliability;
use crate::policy::CacheMode;
use crate::runtime::{ComputeDevice, Violation};
use candle_core::DType;

#[test]
fn values_are_shown_as_they_were_written() {
    assert_eq!(shown(&ParameterValue::Double(0.85)), "0.85");
    assert_eq!(shown(&ParameterValue::Double(0.85f32 as f64)), "0.85");
    assert_eq!(
        shown(&ParameterValue::Double(0.1 + 0.2)),
        "0.30000000000000004"
    );
    assert_eq!(shown(&ParameterValue::Double(30.0)), "30.0");
    assert_eq!(shown(&ParameterValue::String("tf_eval".into())), "tf_eval");
    assert_eq!(shown(&ParameterValue::IntegerArray(vec![1, 2])), "[1, 2]");
}

#[test]
fn defaults_match_the_issue() {
    let s = Settings::default();
    assert_eq!(s.cache.margin_threshold, 0.65);
    assert_eq!(s.cache.mode, CacheMode::Gated);
    assert_eq!(s.checkpoint, None);
    assert_eq!(s.image_reliability, Reliability::BestEffort);
    assert_eq!(s.image_depth, 1);
    assert_eq!(s.instruction_reliability, Reliability::Reliable);
}

#[test]
fn bad_values_are_refused_and_the_old_one_stays() {
    let mut s = Settings::default();
    let err = s
        .apply("margin_threshold", &ParameterValue::Double(1.5))
        .unwrap_err();
    assert_eq!(err, "margin_threshold 1.5 is outside [0, 1]");
    let err = s
        .apply("margin_threshold", &ParameterValue::String("x".into()))
        .unwrap_err();
    assert_eq!(err, "margin_threshold must be a double, got a string");
    assert_eq!(s.cache.margin_threshold, 0.65);
    assert!(s
        .apply("cache_mode", &ParameterValue::String("lru".into()))
        .is_err());
    s.apply("cache_mode", &ParameterValue::String("full".into()))
        .unwrap();
    assert_eq!(s.cache.mode, CacheMode::Full);
    assert!(s
        .apply("action_low", &ParameterValue::DoubleArray(vec![0.0; 6]))
        .is_err());
    s.apply("action_high", &ParameterValue::DoubleArray(vec![0.0; 7]))
        .unwrap();
    let err = s
        .apply("action_low", &ParameterValue::DoubleArray(vec![1.0; 7]))
        .unwrap_err();
    assert!(err.contains("above action_high"), "{err}");
    assert_eq!(s.action_low, None);
    assert!(s.apply("no_such", &ParameterValue::Integer(1)).is_err());
}

#[test]
fn quantize_takes_the_block_formats_or_none() {
    let mut s = Settings::default();
    assert_eq!(s.quantize, None);
    s.apply("quantize", &ParameterValue::String("q4k".into()))
        .unwrap();
    assert_eq!(s.quantize, Some(LlmQuant::Q4k));
    let err = s
        .apply("quantize", &ParameterValue::String("q5_1".into()))
        .unwrap_err();
    assert!(err.contains("unknown quantization \"q5_1\""), "{err}");
    assert_eq!(s.quantize, Some(LlmQuant::Q4k));
    s.apply("quantize", &ParameterValue::String("none".into()))
        .unwrap();
    assert_eq!(s.quantize, None);
}

#[test]
fn device_and_dtype_take_their_names_and_keep_the_old_value_on_a_bad_one() {
    let mut s = Settings::default();
    assert_eq!((s.device, s.dtype), (ComputeDevice::Cpu, None));
    s.apply("device", &ParameterValue::String("cuda:1".into()))
        .unwrap();
    s.apply("dtype", &ParameterValue::String("bf16".into()))
        .unwrap();
    assert_eq!(
        (s.device, s.dtype),
        (ComputeDevice::Cuda(1), Some(DType::BF16))
    );
    let err = s
        .apply("device", &ParameterValue::String("gpu".into()))
        .unwrap_err();
    assert!(err.contains("expected cpu, cuda or cuda:N"), "{err}");
    assert!(s
        .apply("dtype", &ParameterValue::String("f64".into()))
        .is_err());
    assert_eq!(
        (s.device, s.dtype),
        (ComputeDevice::Cuda(1), Some(DType::BF16))
    );
    s.apply("dtype", &ParameterValue::String("auto".into()))
        .unwrap();
    assert_eq!(s.dtype, None);
}

#[test]
fn layers_are_checked_against_the_model_depth() {
    let mut s = Settings {
        depth: Some(4),
        ..Settings::default()
    };
    assert!(s
        .apply("attention_layer", &ParameterValue::Integer(4))
        .is_err());
    s.apply("attention_layer", &ParameterValue::Integer(3))
        .unwrap();
    assert_eq!(s.cache.attention_layer, Some(3));
    s.apply("attention_layer", &ParameterValue::Integer(-1))
        .unwrap();
    assert_eq!(s.cache.attention_layer, None);
    assert!(s
        .apply("reuse_layers", &ParameterValue::IntegerArray(vec![1, 4]))
        .is_err());
    s.apply("reuse_layers", &ParameterValue::IntegerArray(vec![1, 3]))
        .unwrap();
    assert_eq!(s.cache.reuse_layers, Some(vec![1, 3]));
}

#[test]
fn declared_ranges_are_the_ones_enforced() {
    for spec in specs() {
        let mut s = Settings::default();
        // The quantile's floor and ceiling bound each other: widest apart, each takes
        // its whole range.
        s.cache.margin_threshold_floor = 0.0;
        s.cache.margin_threshold_ceiling = 1.0;
        match spec.range {
            Range::Float(lo, hi) => {
                assert!(
                    s.apply(spec.name, &ParameterValue::Double(lo)).is_ok(),
                    "{}",
                    spec.name
                );
                assert!(
                    s.apply(spec.name, &ParameterValue::Double(hi)).is_ok(),
                    "{}",
                    spec.name
                );
                assert!(
                    s.apply(spec.name, &ParameterValue::Double(hi + 1e-3))
                        .is_err(),
                    "{}",
                    spec.name
                );
                assert!(
                    s.apply(spec.name, &ParameterValue::Double(lo - 1e-3))
                        .is_err(),
                    "{}",
                    spec.name
                );
            }
            Range::Int(lo, hi) => {
                assert!(
                    s.apply(spec.name, &ParameterValue::Integer(lo)).is_ok(),
                    "{}",
                    spec.name
                );
                assert!(
                    s.apply(spec.name, &ParameterValue::Integer(hi)).is_ok(),
                    "{}",
                    spec.name
                );
                assert!(
                    s.apply(spec.name, &ParameterValue::Integer(hi + 1))
                        .is_err(),
                    "{}",
                    spec.name
                );
                assert!(
                    s.apply(spec.name, &ParameterValue::Integer(lo - 1))
                        .is_err(),
                    "{}",
                    spec.name
                );
            }
            Range::None => {}
        }
    }
}

#[test]
fn bounds_configure_the_guard_and_values_are_coerced() {
    let mut s = Settings::default();
    s.apply("action_low", &ParameterValue::IntegerArray(vec![-1; 7]))
        .unwrap();
    s.apply("action_high", &ParameterValue::DoubleArray(vec![0.5; 7]))
        .unwrap();
    s.apply("stale_image_timeout", &ParameterValue::Double(2.0))
        .unwrap();
    let guard = s.guard_config();
    assert_eq!(guard.low, Some(vec![-1.0; 7]));
    assert_eq!(guard.high, Some(vec![0.5; 7]));
    assert_eq!((guard.action_dim, guard.stale_timeout), (7, 2.0));
    assert!(s
        .apply("action_low", &ParameterValue::DoubleArray(vec![0.0; 6]))
        .unwrap_err()
        .contains("7 values"));
    assert!(s
        .apply("action_low", &ParameterValue::DoubleArray(vec![1.0; 7]))
        .unwrap_err()
        .contains("above action_high"));
    assert_eq!(
        coerce(&ParameterValue::Double(0.0), ParameterValue::Integer(1)),
        ParameterValue::Double(1.0)
    );
    assert_eq!(
        coerce(
            &ParameterValue::IntegerArray(vec![]),
            ParameterValue::StringArray(vec![])
        ),
        ParameterValue::IntegerArray(vec![])
    );
}

#[test]
fn every_rows_default_applies_and_round_trips() {
    let defaults = Settings::default();
    for spec in specs() {
        let mut s = Settings::default();
        s.apply(spec.name, &spec.default)
            .unwrap_or_else(|e| panic!("{}: {e}", spec.name));
        assert_eq!(format!("{s:?}"), format!("{defaults:?}"), "{}", spec.name);
        // Away and back: the default is a value like any other.
        let other = match &spec.default {
            ParameterValue::Boolean(b) => ParameterValue::Boolean(!b),
            _ => continue,
        };
        s.apply(spec.name, &other).unwrap();
        assert_ne!(format!("{s:?}"), format!("{defaults:?}"), "{}", spec.name);
        s.apply(spec.name, &spec.default).unwrap();
        assert_eq!(format!("{s:?}"), format!("{defaults:?}"), "{}", spec.name);
    }
    let names: std::collections::BTreeSet<_> = specs().iter().map(|s| s.name).collect();
    assert_eq!(names.len(), specs().len(), "a parameter declared twice");
}

#[test]
fn descriptions_tell_the_declared_range() {
    for spec in specs() {
        assert!(!spec.description.contains("{range}"), "{}", spec.name);
        let told = match spec.range {
            Range::None => continue,
            Range::Float(lo, hi) => format!("in [{lo}, {hi}]"),
            Range::Int(lo, hi) => format!("in [{lo}, {hi}]"),
        };
        assert!(spec.description.contains(&told), "{}", spec.name);
    }
}

#[test]
fn the_guard_rows_hold_the_nodes_defaults_and_gvlas() {
    let node = Settings::default().guard_config();
    assert_eq!((node.stale_timeout, node.action_scale), (1.0, 1.0));
    assert_eq!(
        (node.on_violation, node.low, node.high),
        (Violation::Clip, None, None)
    );
    // Replay runs bags out of their time: no staleness limit, and no upper bound.
    let gvla = GuardValues::gvla_default();
    assert_eq!((gvla.stale_image_timeout, gvla.action_scale), (0.0, 1.0));
    assert_eq!(
        (gvla.limit_violation, gvla.action_low, gvla.action_high),
        (Violation::Clip, None, None)
    );
    for flag in GUARD {
        let spec = spec(flag.name).expect("a guard knob is a parameter");
        assert_eq!(spec.when, When::Live, "{}", flag.name);
        assert!(flag.help().contains(flag.name), "{}", flag.name);
    }
    let flag = |name| GUARD.iter().find(|g| g.name == name).unwrap();
    let mut values = gvla.clone();
    let v = flag("stale_image_timeout").value("5000").unwrap();
    values.set("stale_image_timeout", &v).unwrap();
    assert_eq!(values.stale_image_timeout, 5000.0);
    assert!(Settings::default()
        .apply("stale_image_timeout", &v)
        .unwrap_err()
        .contains("outside [0, 3600]"));
    let err = flag("action_low").value("1,2").unwrap_err();
    assert!(err.starts_with("action_low must hold 7 values"), "{err}");
}
