//! The node's parameters as the parameter services see them: described by their specs,
//! changeable by their [`When`], checked together by [`Settings::apply`].

use ros2_client::parameters::NumericRange;
use ros2_client::Parameter;

use super::{changeable, spec, Range, Settings, When};
use crate::node::ros::param_services::{Descriptor, ParameterRules};
use crate::node::shared::Shared;

impl ParameterRules for Shared {
    fn describe(&self, name: &str) -> Option<Descriptor> {
        let spec = spec(name)?;
        let range = match spec.range {
            Range::None => NumericRange::NotSpecified,
            Range::Float(from_value, to_value) => NumericRange::FloatingPointRange {
                from_value,
                to_value,
                step: 0.0,
            },
            Range::Int(from_value, to_value) => NumericRange::IntegerRange {
                from_value,
                to_value,
                step: 1,
            },
        };
        Some(Descriptor {
            description: spec.description.to_string(),
            range,
            read_only: spec.when != When::Live,
        })
    }

    /// Each value against the ones before it: the settings they make together must hold.
    fn check(&self, params: &[Parameter]) -> Result<(), String> {
        let mut settings = Settings::clone(&self.settings());
        for p in params {
            if let Some(spec) = spec(&p.name) {
                changeable(spec, self.is_unconfigured())?;
                settings.apply(&p.name, &p.value)?;
            }
        }
        Ok(())
    }

    /// `use_sim_time` is handed to the worker here: ros2-client's store keeps it to itself,
    /// past the validator and the set action.
    fn after_set(&self, p: &Parameter) -> Result<(), String> {
        if p.name == "use_sim_time" {
            self.apply_setting(&p.name, &p.value)?;
        }
        Ok(())
    }
}
