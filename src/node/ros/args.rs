//! The ROS 2 command line (`--ros-args -p name:=value --params-file F -r from:=to`), the
//! parameters-file YAML format and ROS name resolution with remapping.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use ros2_client::ParameterValue;
use yaml_rust2::{Yaml, YamlLoader};

/// One parameter assignment, from `-p` or a parameters file, in command-line order.
#[derive(Debug, Clone, PartialEq)]
pub struct Assignment {
    pub name: String,
    pub value: ParameterValue,
    /// Where it came from, for error messages.
    pub origin: String,
}

/// What follows `--ros-args`; everything else stays with the program's own options.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct RosArgs {
    /// `-p` values and parameters-file paths, in order (later wins).
    pub params: Vec<ParamSource>,
    /// `-r from:=to`, without `__node` / `__ns`.
    pub remaps: Vec<(String, String)>,
    pub node_name: Option<String>,
    pub namespace: Option<String>,
    pub log_level: Option<String>,
}

#[derive(Debug, Clone, PartialEq)]
pub enum ParamSource {
    Single(Assignment),
    File(PathBuf),
}

fn split_assignment<'a>(flag: &str, arg: &'a str) -> Result<(&'a str, &'a str)> {
    match arg.split_once(":=") {
        Some((k, v)) if !k.is_empty() => Ok((k, v)),
        _ => bail!("{flag} expects NAME:=VALUE, got {arg:?}"),
    }
}

/// Splits `argv` (without the program name) into the program's own arguments and the ROS
/// arguments, as rcl does: `--ros-args` opens a ROS section, `--` closes it.
pub fn split_args(argv: &[String]) -> Result<(Vec<String>, RosArgs)> {
    let mut own = Vec::new();
    let mut ros = RosArgs::default();
    let mut it = argv.iter();
    while let Some(arg) = it.next() {
        if arg != "--ros-args" {
            own.push(arg.clone());
            continue;
        }
        while let Some(arg) = it.next() {
            let mut value = |flag: &str| it.next().with_context(|| format!("{flag} needs a value"));
            match arg.as_str() {
                "--" => break,
                "--ros-args" => {}
                "-p" | "--param" => {
                    let (name, text) = split_assignment(arg, value(arg)?)?;
                    ros.params.push(ParamSource::Single(Assignment {
                        name: name.to_string(),
                        value: parse_value(text).with_context(|| format!("-p {name}:={text}"))?,
                        origin: format!("-p {name}"),
                    }));
                }
                "--params-file" => ros.params.push(ParamSource::File(PathBuf::from(value(arg)?))),
                "-r" | "--remap" => {
                    let (from, to) = split_assignment(arg, value(arg)?)?;
                    match from {
                        "__node" | "__name" => ros.node_name = Some(to.to_string()),
                        "__ns" => ros.namespace = Some(to.to_string()),
                        _ => ros.remaps.push((from.to_string(), to.to_string())),
                    }
                }
                "--log-level" => ros.log_level = Some(value(arg)?.clone()),
                "--enable-rosout-logs" | "--disable-stdout-logs" | "--enable-stdout-logs" => {}
                other => bail!("unsupported ROS argument {other:?} (supported: -p, --params-file, -r, --log-level)"),
            }
        }
    }
    Ok((own, ros))
}

fn yaml_to_value(y: &Yaml) -> Result<ParameterValue> {
    Ok(match y {
        Yaml::Boolean(b) => ParameterValue::Boolean(*b),
        Yaml::Integer(i) => ParameterValue::Integer(*i),
        Yaml::Real(_) => ParameterValue::Double(y.as_f64().context("not a number")?),
        Yaml::String(s) => ParameterValue::String(s.clone()),
        Yaml::Array(items) => {
            if items.is_empty() {
                // ROS cannot type an empty list either; the declared type decides.
                return Ok(ParameterValue::StringArray(vec![]));
            }
            let values = items
                .iter()
                .map(yaml_to_value)
                .collect::<Result<Vec<_>>>()?;
            let all = |f: fn(&ParameterValue) -> bool| values.iter().all(f);
            if all(|v| matches!(v, ParameterValue::Boolean(_))) {
                ParameterValue::BooleanArray(
                    values
                        .iter()
                        .map(|v| matches!(v, ParameterValue::Boolean(true)))
                        .collect(),
                )
            } else if all(|v| matches!(v, ParameterValue::Integer(_))) {
                ParameterValue::IntegerArray(
                    values
                        .iter()
                        .map(|v| {
                            if let ParameterValue::Integer(i) = v {
                                *i
                            } else {
                                0
                            }
                        })
                        .collect(),
                )
            } else if all(|v| matches!(v, ParameterValue::Integer(_) | ParameterValue::Double(_))) {
                ParameterValue::DoubleArray(
                    values
                        .iter()
                        .map(|v| match v {
                            ParameterValue::Integer(i) => *i as f64,
                            ParameterValue::Double(d) => *d,
                            _ => 0.0,
                        })
                        .collect(),
                )
            } else if all(|v| matches!(v, ParameterValue::String(_))) {
                ParameterValue::StringArray(
                    values
                        .iter()
                        .map(|v| {
                            if let ParameterValue::String(s) = v {
                                s.clone()
                            } else {
                                String::new()
                            }
                        })
                        .collect(),
                )
            } else {
                bail!("a list must hold values of one type");
            }
        }
        Yaml::Null => bail!("an empty value cannot be a parameter"),
        other => bail!("unsupported YAML value {other:?}"),
    })
}

/// Parses a `-p` value the way ROS does: as a YAML scalar or flow sequence.
pub fn parse_value(text: &str) -> Result<ParameterValue> {
    if text.is_empty() {
        return Ok(ParameterValue::String(String::new()));
    }
    let docs =
        YamlLoader::load_from_str(text).map_err(|e| anyhow::anyhow!("bad YAML value: {e}"))?;
    match docs.as_slice() {
        [doc] => yaml_to_value(doc),
        _ => bail!("bad value {text:?}"),
    }
}

/// Does a parameters-file key (`/**`, `/ns/*`, `node`, `/ns/node`) select this node?
fn key_matches(pattern: &str, fqn: &str) -> bool {
    fn glob(p: &[&str], n: &[&str]) -> bool {
        match (p.first(), n.first()) {
            (None, None) => true,
            (Some(&"**"), _) => glob(&p[1..], n) || (!n.is_empty() && glob(p, &n[1..])),
            (Some(&"*"), Some(_)) => glob(&p[1..], &n[1..]),
            (Some(a), Some(b)) => a == b && glob(&p[1..], &n[1..]),
            _ => false,
        }
    }
    let pattern = pattern.trim_start_matches('/');
    let p: Vec<&str> = pattern.split('/').filter(|s| !s.is_empty()).collect();
    let n: Vec<&str> = fqn.split('/').filter(|s| !s.is_empty()).collect();
    glob(&p, &n)
}

fn flatten(prefix: &str, y: &Yaml, out: &mut Vec<(String, Yaml)>) {
    match y {
        Yaml::Hash(map) => {
            for (k, v) in map {
                let key = match k {
                    Yaml::String(s) => s.clone(),
                    other => format!("{other:?}"),
                };
                let name = if prefix.is_empty() {
                    key
                } else {
                    format!("{prefix}.{key}")
                };
                flatten(&name, v, out);
            }
        }
        other => out.push((prefix.to_string(), other.clone())),
    }
}

/// The assignments a ROS 2 parameters file makes to the node `fqn`, in file order.
pub fn read_params_file(path: &Path, fqn: &str) -> Result<Vec<Assignment>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read params file {}", path.display()))?;
    let docs = YamlLoader::load_from_str(&text)
        .map_err(|e| anyhow::anyhow!("{}: bad YAML: {e}", path.display()))?;
    let mut out = Vec::new();
    for doc in &docs {
        let Yaml::Hash(nodes) = doc else {
            bail!("{}: expected a mapping of node names", path.display());
        };
        for (key, body) in nodes {
            let key = key
                .as_str()
                .with_context(|| format!("{}: node keys must be strings", path.display()))?;
            if !key_matches(key, fqn) {
                continue;
            }
            let params = &body["ros__parameters"];
            if params.is_badvalue() {
                bail!("{}: {key} has no ros__parameters", path.display());
            }
            let mut flat = Vec::new();
            flatten("", params, &mut flat);
            for (name, value) in flat {
                let value = yaml_to_value(&value)
                    .with_context(|| format!("{}: parameter {name}", path.display()))?;
                out.push(Assignment {
                    name,
                    value,
                    origin: format!("{} ({key})", path.display()),
                });
            }
        }
    }
    Ok(out)
}

/// Node name, namespace and topic remaps; resolves names the ROS 2 way.
#[derive(Debug, Clone)]
pub struct Names {
    pub node: String,
    pub namespace: String,
    remaps: Vec<(String, String)>,
    /// A robot of several: its namespace, which prefixes the node's absolute topics.
    robot: Option<String>,
}

/// Topics every robot of a process shares: time, the TF tree (frames carry the robot's
/// prefix), the diagnostics aggregator's input.
const SHARED_TOPICS: [&str; 4] = ["/clock", "/tf", "/tf_static", "/diagnostics"];

impl Names {
    pub fn new(default_node: &str, ros: &RosArgs) -> Self {
        let node = ros
            .node_name
            .clone()
            .unwrap_or_else(|| default_node.to_string());
        let mut namespace = ros.namespace.clone().unwrap_or_else(|| "/".to_string());
        if !namespace.starts_with('/') {
            namespace.insert(0, '/');
        }
        if namespace.len() > 1 && namespace.ends_with('/') {
            namespace.pop();
        }
        let mut names = Self {
            node,
            namespace,
            remaps: Vec::new(),
            robot: None,
        };
        names.remaps = ros
            .remaps
            .iter()
            .map(|(from, to)| (names.expand(from), names.expand(to)))
            .collect();
        names
    }

    /// The names of robot `robot` (an absolute namespace) of several: its node in that
    /// namespace (under the process's own), its topics under it too; remaps as given.
    pub fn for_robot(&self, robot: &str) -> Names {
        let namespace = if self.namespace == "/" {
            robot.to_string()
        } else {
            format!("{}{robot}", self.namespace)
        };
        Names {
            node: self.node.clone(),
            robot: Some(namespace.clone()),
            namespace,
            remaps: self.remaps.clone(),
        }
    }

    pub fn fully_qualified_node(&self) -> String {
        if self.namespace == "/" {
            format!("/{}", self.node)
        } else {
            format!("{}/{}", self.namespace, self.node)
        }
    }

    /// Absolute form of a name: `/abs`, `~/private`, or `relative` (to the namespace).
    fn expand(&self, name: &str) -> String {
        if name.starts_with('/') {
            // A name already under the robot's namespace is its own: resolving is idempotent.
            match &self.robot {
                Some(robot)
                    if !SHARED_TOPICS.contains(&name)
                        && !name.starts_with(&format!("{robot}/")) =>
                {
                    format!("{robot}{name}")
                }
                _ => name.to_string(),
            }
        } else if let Some(rest) = name.strip_prefix('~') {
            format!("{}{}", self.fully_qualified_node(), rest)
        } else if self.namespace == "/" {
            format!("/{name}")
        } else {
            format!("{}/{name}", self.namespace)
        }
    }

    /// Whether a `-r` rule names this topic or service.
    pub fn is_remapped(&self, name: &str) -> bool {
        let expanded = self.expand(name);
        self.remaps.iter().any(|(from, _)| *from == expanded)
    }

    /// The absolute name a topic or service ends up on, remaps applied (first match wins).
    pub fn resolve(&self, name: &str) -> String {
        let expanded = self.expand(name);
        self.remaps
            .iter()
            .find(|(from, _)| *from == expanded)
            .map_or(expanded, |(_, to)| to.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn argv(s: &str) -> Vec<String> {
        s.split_whitespace().map(String::from).collect()
    }

    #[test]
    fn a_robot_of_several_has_its_node_and_topics_under_its_namespace() {
        let (_, ros) = split_args(&argv("--ros-args -r /arm_b/camera/image_raw:=/cams/b")).unwrap();
        let base = Names::new("gated_vla_node", &ros);
        let (a, b) = (base.for_robot("/arm_a"), base.for_robot("/arm_b"));
        assert_eq!(a.fully_qualified_node(), "/arm_a/gated_vla_node");
        assert_eq!(a.resolve("/camera/image_raw"), "/arm_a/camera/image_raw");
        assert_eq!(
            a.resolve("/arm_a/camera/image_raw"),
            "/arm_a/camera/image_raw"
        );
        assert_eq!(b.resolve("/camera/image_raw"), "/cams/b", "remapped");
        assert_eq!(a.resolve("~/reset"), "/arm_a/gated_vla_node/reset");
        for shared in ["/clock", "/tf", "/tf_static", "/diagnostics"] {
            assert_eq!(a.resolve(shared), shared);
        }
    }

    #[test]
    fn the_issue_command_line() {
        let (own, ros) = split_args(&argv(
            "--ros-args -p margin_threshold:=0.5 --params-file params/X.yaml -r __node:=vla -r __ns:=/arm -r /camera/image_raw:=/cam/color",
        ))
        .unwrap();
        assert!(own.is_empty());
        assert_eq!(ros.node_name.as_deref(), Some("vla"));
        assert_eq!(ros.namespace.as_deref(), Some("/arm"));
        assert_eq!(ros.params.len(), 2);
        assert!(
            matches!(&ros.params[0], ParamSource::Single(a) if a.value == ParameterValue::Double(0.5))
        );
        assert_eq!(ros.params[1], ParamSource::File("params/X.yaml".into()));
        let names = Names::new("gated_vla_node", &ros);
        assert_eq!(names.fully_qualified_node(), "/arm/vla");
        assert_eq!(names.resolve("/camera/image_raw"), "/cam/color");
        assert_eq!(names.resolve("/vla/instruction"), "/vla/instruction");
        assert_eq!(names.resolve("~/reset"), "/arm/vla/reset");
        assert_eq!(names.resolve("relative"), "/arm/relative");
        assert!(names.is_remapped("/camera/image_raw"));
        assert!(!names.is_remapped("/camera/image_raw/compressed"));
    }

    #[test]
    fn own_arguments_stay_outside_the_ros_section() {
        let (own, ros) = split_args(&argv("--help --ros-args -r a:=b -- --version")).unwrap();
        assert_eq!(own, argv("--help --version"));
        assert_eq!(ros.remaps, vec![("a".into(), "b".into())]);
        assert!(split_args(&argv("--ros-args -p novalue")).is_err());
        assert!(split_args(&argv("--ros-args --frobnicate")).is_err());
        assert!(split_args(&argv("--ros-args -p")).is_err());
    }

    #[test]
    fn values_are_yaml_typed() {
        assert_eq!(parse_value("3").unwrap(), ParameterValue::Integer(3));
        assert_eq!(parse_value("0.5").unwrap(), ParameterValue::Double(0.5));
        assert_eq!(parse_value("true").unwrap(), ParameterValue::Boolean(true));
        assert_eq!(
            parse_value("gated").unwrap(),
            ParameterValue::String("gated".into())
        );
        assert_eq!(
            parse_value("[2, 6, 9]").unwrap(),
            ParameterValue::IntegerArray(vec![2, 6, 9])
        );
        assert_eq!(
            parse_value("[1, 0.5]").unwrap(),
            ParameterValue::DoubleArray(vec![1.0, 0.5])
        );
        assert!(parse_value("[1, a]").is_err());
    }

    #[test]
    fn params_file_keys_select_nodes() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.yaml");
        std::fs::write(
            &path,
            "/**:\n  ros__parameters:\n    cache_mode: full\n/arm/vla:\n  ros__parameters:\n    margin_threshold: 0.5\n    nested:\n      x: 1\nother:\n  ros__parameters:\n    margin_threshold: 0.1\n",
        )
        .unwrap();
        let got = read_params_file(&path, "/arm/vla").unwrap();
        let pairs: Vec<_> = got
            .iter()
            .map(|a| (a.name.as_str(), a.value.clone()))
            .collect();
        assert_eq!(
            pairs,
            vec![
                ("cache_mode", ParameterValue::String("full".into())),
                ("margin_threshold", ParameterValue::Double(0.5)),
                ("nested.x", ParameterValue::Integer(1)),
            ]
        );
        assert!(key_matches("/arm/*", "/arm/vla"));
        assert!(key_matches("vla", "/vla"));
        assert!(!key_matches("/arm/*", "/vla"));
        assert!(key_matches("/**/vla", "/a/b/vla"));
        std::fs::write(&path, "/**:\n  params: {}\n").unwrap();
        assert!(read_params_file(&path, "/vla").is_err());
    }
}
