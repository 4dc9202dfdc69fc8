//! What the node starts with: parameter values (defaults, parameters files, `-p`), the
//! engine built by the runtime with the user's cache settings over the model family's, and
//! the node options that route every later parameter change through [`Settings::apply`].

use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use anyhow::Result;
use ros2_client::{NodeOptions, ParameterValue};

use super::params::{self, Settings};
use super::ros::args::{read_params_file, ParamSource, RosArgs};
use super::shared::Shared;
use crate::model::LoadOptions;
use crate::policy::cache_config as knob;
use crate::policy::{CacheConfig, CacheOverrides, Engine};
use crate::runtime::{EngineSpec, ModelCache};

/// The parameter values the node starts with, and the names the user set.
#[derive(Clone)]
pub struct StartupParameters {
    pub settings: Settings,
    pub values: BTreeMap<String, ParameterValue>,
    pub explicit: BTreeSet<String>,
}

/// The parameter values the node starts with: defaults, then parameters files, then `-p`.
pub fn startup_parameters(ros: &RosArgs, fqn: &str) -> Result<StartupParameters> {
    let mut settings = Settings::default();
    let mut values: BTreeMap<String, ParameterValue> = params::specs()
        .iter()
        .map(|s| (s.name.to_string(), s.default.clone()))
        .collect();
    // As in rcl: parameters files in order, then `-p` in order, so `-p` wins.
    let mut assignments = Vec::new();
    for source in &ros.params {
        if let ParamSource::File(path) = source {
            assignments.extend(read_params_file(path, fqn)?);
        }
    }
    for source in &ros.params {
        if let ParamSource::Single(a) = source {
            assignments.push(a.clone());
        }
    }
    let mut explicit = BTreeSet::new();
    for a in assignments {
        let Some(declared) = values.get(&a.name) else {
            // Every robot's node reads the same `-p`: said once a process.
            static SAID: Mutex<BTreeSet<String>> = Mutex::new(BTreeSet::new());
            let mut said = SAID.lock().unwrap_or_else(|p| p.into_inner());
            if said.insert(format!("{} {}", a.origin, a.name)) {
                tracing::warn!(origin = %a.origin, "ignoring unknown parameter {:?}", a.name);
            }
            continue;
        };
        let value = params::coerce(declared, a.value);
        settings
            .apply(&a.name, &value)
            .map_err(|reason| anyhow::anyhow!("{}: {reason}", a.origin))?;
        explicit.insert(a.name.clone());
        values.insert(a.name, value);
    }
    Ok(StartupParameters {
        settings,
        values,
        explicit,
    })
}

/// The cache knobs the user set; the rest take the model family's defaults.
fn cache_overrides(cache: &CacheConfig, explicit: &BTreeSet<String>) -> CacheOverrides {
    let mut overrides = CacheOverrides::default();
    for knob in knob::KNOBS.iter().filter(|k| explicit.contains(k.name)) {
        let value = cache.get(knob.name).expect("a knob of the table");
        overrides
            .set(knob.name, &value)
            .expect("a value read from the same table");
    }
    overrides
}

/// Builds the engine and makes the parameters show the cache settings it resolved (an
/// OpenVLA-OFT checkpoint's θ_m 0.50, patch counts scaled to the model's grid).
pub fn build_engine(startup: &mut StartupParameters, models: &ModelCache) -> Result<Engine> {
    let settings = &mut startup.settings;
    crate::threads::configure((settings.num_threads > 0).then_some(settings.num_threads))?;
    let spec = EngineSpec {
        checkpoint: settings.checkpoint.clone(),
        load: LoadOptions {
            dtype: settings
                .dtype
                .unwrap_or(settings.device.default_dtype(settings.quantize.is_some())),
            quantize: settings.quantize,
        },
        device: settings.device,
        cache: cache_overrides(&settings.cache, &startup.explicit),
        preprocessing: settings.preprocessing,
        unnorm_key: settings.unnorm_key.clone(),
    };
    let engine = spec.build_sharing(models)?;
    let resolved = engine.cache_config();
    // The family defaults the engine resolved (OFT's θ_m, patch counts for the grid).
    for knob in knob::KNOBS
        .iter()
        .filter(|k| !startup.explicit.contains(k.name))
    {
        let value = resolved.get(knob.name).expect("a knob of the table");
        startup
            .values
            .insert(knob.name.to_string(), params::parameter(value));
    }
    settings.cache = resolved.clone();
    settings.depth = Some(engine.model().config.text_config.num_hidden_layers);
    Ok(engine)
}

/// Declares every parameter with its start-up value; the validator refuses bad values and
/// changes to start-up-only parameters, the set action hands good ones to the worker. The
/// parameter services are ours ([`super::ros::param_services`]), for descriptions and ranges.
pub fn node_options(
    values: &BTreeMap<String, ParameterValue>,
    shared: &Arc<Shared>,
    started: &Arc<AtomicBool>,
) -> NodeOptions {
    let mut options = NodeOptions::new()
        .enable_rosout(true)
        .start_parameter_services(false);
    for (name, value) in values {
        options = options.declare_parameter(name, value.clone());
    }
    let (check, is_started) = (Arc::clone(shared), Arc::clone(started));
    let (apply, log) = (Arc::clone(shared), Arc::clone(started));
    options
        .parameter_validator(Box::new(move |name, value| {
            let Some(spec) = params::spec(name) else {
                return Ok(()); // Undeclared names: the store's own rules apply.
            };
            if is_started.load(Ordering::SeqCst) {
                params::changeable(spec, check.is_unconfigured())?;
            }
            check.check_setting(name, value)
        }))
        .parameter_set_action(Box::new(move |name, value| {
            if params::spec(name).is_none() {
                return Ok(());
            }
            apply.apply_setting(name, value)?;
            if log.load(Ordering::SeqCst) {
                tracing::info!("parameter {name} = {}", params::shown(value));
            }
            Ok(())
        }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::node::ros::args::ParamSource;
    use crate::runtime::ComputeDevice;

    /// Every file in `params/` names only parameters the node declares, with values it takes.
    #[test]
    fn the_shipped_parameter_files_load() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("params");
        let mut files: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "yaml"))
            .collect();
        files.sort();
        assert!(files.len() >= 3, "{files:?}");
        for file in files {
            let assignments = read_params_file(&file, "/gated_vla_node").unwrap();
            for a in &assignments {
                assert!(
                    params::spec(&a.name).is_some(),
                    "{}: unknown {}",
                    file.display(),
                    a.name
                );
            }
            let ros = RosArgs {
                params: vec![ParamSource::File(file.clone())],
                ..Default::default()
            };
            let startup = startup_parameters(&ros, "/gated_vla_node")
                .unwrap_or_else(|e| panic!("{}: {e:#}", file.display()));
            if file.ends_with("openvla_7b_libero.yaml") {
                assert_eq!(startup.settings.device, ComputeDevice::Cuda(0));
                assert_eq!(startup.settings.dtype, None, "auto: bf16 on the GPU");
            }
        }
    }
}
