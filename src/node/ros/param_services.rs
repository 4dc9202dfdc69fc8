//! The six rcl_interfaces parameter services, served here rather than by ros2-client so
//! that `describe_parameters` (`ros2 param describe`) carries each parameter's
//! description, range and read-only flag. Values still live in ros2-client's store: sets go
//! through `Node::set_parameter`, so the validator, the set action and /parameter_events
//! work as before. What a parameter is and whether a set may happen are the node's
//! [`ParameterRules`].

use std::cell::RefCell;

use anyhow::Result;
use ros2_client::parameters::{raw, NumericRange, ParameterDescriptor};
use ros2_client::rcl_interfaces::{
    DescribeParametersRequest, DescribeParametersResponse, GetParameterTypesRequest,
    GetParameterTypesResponse, GetParametersRequest, GetParametersResponse, ListParametersRequest,
    ListParametersResponse, ListParametersResult, SetParametersAtomicallyResponse,
    SetParametersRequest, SetParametersResponse,
};
use ros2_client::{Message, Node, Parameter, ParameterValue, Server};

use super::entities::{self, Wiring};

/// What `describe_parameters` tells of a parameter beyond its name and type.
pub struct Descriptor {
    pub description: String,
    pub range: NumericRange,
    pub read_only: bool,
}

/// A node's rules for its parameters, which the services here follow; the store's own
/// (declared names, fixed types) are checked here first.
pub trait ParameterRules {
    /// What a declared parameter is; `None`: one described from its value alone.
    fn describe(&self, name: &str) -> Option<Descriptor>;
    /// Whether these values may be set, all together, now.
    fn check(&self, params: &[Parameter]) -> Result<(), String>;
    /// After the store took a value: what it keeps to itself (past the validator and the set
    /// action) handed on.
    fn after_set(&self, p: &Parameter) -> Result<(), String>;
}

pub struct ParameterServices {
    get: Server<GetParametersRequest, GetParametersResponse>,
    get_types: Server<GetParameterTypesRequest, GetParameterTypesResponse>,
    set: Server<SetParametersRequest, SetParametersResponse>,
    set_atomically: Server<SetParametersRequest, SetParametersAtomicallyResponse>,
    list: Server<ListParametersRequest, ListParametersResponse>,
    describe: Server<DescribeParametersRequest, DescribeParametersResponse>,
}

/// Answers every request of one service at once.
async fn serve<Req, Resp>(server: &Server<Req, Resp>, what: &str, answer: impl Fn(Req) -> Resp)
where
    Req: Message + Clone + 'static,
    Resp: Message + 'static,
{
    entities::serve(server, what, |r| std::future::ready(answer(r))).await
}

fn describe(node: &Node, rules: &impl ParameterRules, name: &str) -> ParameterDescriptor {
    let Some(value) = node.get_parameter(name) else {
        return ParameterDescriptor::unknown(name);
    };
    let Some(d) = rules.describe(name) else {
        return ParameterDescriptor::from_value(name, &value);
    };
    ParameterDescriptor {
        name: name.to_string(),
        param_type: value.to_parameter_type(),
        description: d.description,
        additional_constraints: String::new(),
        read_only: d.read_only,
        dynamic_typing: false,
        range: d.range,
    }
}

/// rclcpp's ListParameters: names with fewer than `depth` dots (0: any), or those at most
/// `depth` levels under a prefix; with the namespaces of the names listed.
fn list(names: Vec<String>, prefixes: &[String], depth: u64) -> ListParametersResult {
    let within = |s: &str| depth == 0 || (s.matches('.').count() as u64) < depth;
    let mut result = ListParametersResult {
        names: vec![],
        prefixes: vec![],
    };
    for name in names {
        let under = prefixes.iter().any(|p| {
            name == *p
                || name
                    .strip_prefix(p.as_str())
                    .and_then(|rest| rest.strip_prefix('.'))
                    .is_some_and(|rest| depth == 0 || (rest.matches('.').count() as u64) < depth)
        });
        if (prefixes.is_empty() && within(&name)) || under {
            if let Some((namespace, _)) = name.rsplit_once('.') {
                if !result.prefixes.iter().any(|p| p == namespace) {
                    result.prefixes.push(namespace.to_string());
                }
            }
            result.names.push(name);
        }
    }
    result
}

/// Declared, and of the type it was declared with: the store's rules.
fn declared(node: &Node, p: &Parameter) -> Result<(), String> {
    let current = node
        .get_parameter(&p.name)
        .ok_or_else(|| format!("parameter {} is not declared", p.name))?;
    if current.to_parameter_type() != p.value.to_parameter_type() {
        return Err(format!("parameter {} cannot change its type", p.name));
    }
    Ok(())
}

/// All-or-nothing: every value is checked against the store's rules and the node's, the
/// values together, before any is set.
fn set_atomically(
    node: &Node,
    rules: &impl ParameterRules,
    params: Vec<Parameter>,
) -> Result<(), String> {
    for (i, p) in params.iter().enumerate() {
        if let Err(e) = declared(node, p) {
            // The first refusal in request order is the one reported: the rules' for a value
            // before this one, if any.
            rules.check(&params[..i])?;
            return Err(e);
        }
    }
    rules.check(&params)?;
    params.into_iter().try_for_each(|p| set_one(node, rules, p))
}

fn set_one(node: &Node, rules: &impl ParameterRules, p: Parameter) -> Result<(), String> {
    node.set_parameter(&p.name, p.value.clone())?;
    rules.after_set(&p)
}

impl ParameterServices {
    pub fn new(w: &mut Wiring, fqn: &str) -> Result<Self> {
        Ok(Self {
            get: w.parameter_service(fqn, "get_parameters", "GetParameters")?,
            get_types: w.parameter_service(fqn, "get_parameter_types", "GetParameterTypes")?,
            set: w.parameter_service(fqn, "set_parameters", "SetParameters")?,
            set_atomically: w.parameter_service(
                fqn,
                "set_parameters_atomically",
                "SetParametersAtomically",
            )?,
            list: w.parameter_service(fqn, "list_parameters", "ListParameters")?,
            describe: w.parameter_service(fqn, "describe_parameters", "DescribeParameters")?,
        })
    }

    /// Serves until the node stops.
    pub async fn run(&self, node: &RefCell<Node>, rules: &impl ParameterRules) {
        let value = |name: &String| {
            node.borrow()
                .get_parameter(name)
                .unwrap_or(ParameterValue::NotSet)
        };
        futures::join!(
            serve(&self.get, "get_parameters", |r: GetParametersRequest| {
                GetParametersResponse {
                    values: r
                        .names
                        .iter()
                        .map(|n| raw::ParameterValue::from(value(n)))
                        .collect(),
                }
            }),
            serve(
                &self.get_types,
                "get_parameter_types",
                |r: GetParameterTypesRequest| {
                    GetParameterTypesResponse {
                        values: r
                            .names
                            .iter()
                            .map(|n| ParameterValue::to_parameter_type_raw(&value(n)))
                            .collect(),
                    }
                }
            ),
            serve(&self.set, "set_parameters", |r: SetParametersRequest| {
                SetParametersResponse {
                    results: r
                        .parameter
                        .into_iter()
                        .map(Parameter::from)
                        .map(|p| set_one(&node.borrow(), rules, p).into())
                        .collect(),
                }
            }),
            serve(
                &self.set_atomically,
                "set_parameters_atomically",
                |r: SetParametersRequest| {
                    let params = r.parameter.into_iter().map(Parameter::from).collect();
                    SetParametersAtomicallyResponse {
                        result: set_atomically(&node.borrow(), rules, params).into(),
                    }
                }
            ),
            serve(&self.list, "list_parameters", |r: ListParametersRequest| {
                ListParametersResponse {
                    result: list(node.borrow().list_parameters(), &r.prefixes, r.depth),
                }
            }),
            serve(
                &self.describe,
                "describe_parameters",
                |r: DescribeParametersRequest| {
                    DescribeParametersResponse {
                        values: r
                            .names
                            .iter()
                            .map(|n| describe(&node.borrow(), rules, n).into())
                            .collect(),
                    }
                }
            ),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn listing_follows_rclcpp() {
        let names = || vec!["a".to_string(), "b.c".to_string(), "b.d.e".to_string()];
        let all = list(names(), &[], 0);
        assert_eq!(all.names, names());
        assert_eq!(all.prefixes, vec!["b".to_string(), "b.d".to_string()]);
        assert_eq!(list(names(), &[], 1).names, vec!["a".to_string()]);
        let under = list(names(), &["b".to_string()], 1);
        assert_eq!(under.names, vec!["b.c".to_string()]);
    }
}
