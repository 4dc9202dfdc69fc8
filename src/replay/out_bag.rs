//! The output bag: a rosbag2 directory (metadata.yaml + one MCAP file) holding, per run,
//! the Action and CacheDiagnostics messages the node would have published (derived from the
//! step records as the node derives them; no Action where the guard refused one), under
//! `/replay/<run>/action` and `/replay/<run>/cache_diagnostics`, stamped with the input
//! frames' log times. Schemas carry the `gated_vla_msgs` definitions as ros2msg, so readers
//! such as `rosbags` need nothing registered beforehand.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use super::bag::to_cdr;
use super::report::RunResult;

pub const ACTION_TYPE: &str = "gated_vla_msgs/msg/Action";
pub const DIAGNOSTICS_TYPE: &str = "gated_vla_msgs/msg/CacheDiagnostics";

const SEPARATOR: &str =
    "================================================================================";
const HEADER_DEPS: &str = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n";
const TIME_DEPS: &str = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";

/// A message definition with its dependencies, in the ros2msg layout rosbag2 writes.
fn definition(main: &str) -> String {
    format!(
        "{}\n{SEPARATOR}\n{HEADER_DEPS}{SEPARATOR}\n{TIME_DEPS}",
        main.trim_end()
    )
}

struct TopicCount {
    topic: String,
    msgtype: &'static str,
    count: u64,
}

fn metadata_yaml(file: &str, topics: &[TopicCount], start: u64, end: u64) -> String {
    let count: u64 = topics.iter().map(|t| t.count).sum();
    let duration = end.saturating_sub(start);
    let mut y = format!(
        "rosbag2_bagfile_information:\n  version: 9\n  storage_identifier: mcap\n  relative_file_paths:\n  - {file}\n  \
         duration:\n    nanoseconds: {duration}\n  starting_time:\n    nanoseconds_since_epoch: {start}\n  \
         message_count: {count}\n  topics_with_message_count:\n"
    );
    for t in topics {
        y += &format!(
            "  - topic_metadata:\n      name: {}\n      type: {}\n      serialization_format: cdr\n      \
             offered_qos_profiles: []\n      type_description_hash: ''\n    message_count: {}\n",
            t.topic, t.msgtype, t.count
        );
    }
    y += &format!(
        "  compression_format: ''\n  compression_mode: ''\n  files:\n  - path: {file}\n    starting_time:\n      \
         nanoseconds_since_epoch: {start}\n    duration:\n      nanoseconds: {duration}\n    message_count: {count}\n  \
         custom_data: {{}}\n  ros_distro: jazzy\n"
    );
    y
}

/// Writes `dir` (which must not exist yet) and returns the MCAP file's path.
pub fn write(dir: &Path, runs: &[RunResult]) -> Result<PathBuf> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let name = format!(
        "{}_0.mcap",
        dir.file_name().and_then(|n| n.to_str()).unwrap_or("replay")
    );
    let path = dir.join(&name);
    let file = File::create(&path).with_context(|| format!("cannot create {}", path.display()))?;
    let mut writer = mcap::WriteOptions::new()
        .profile("ros2")
        .library("gated_vla replay")
        .compression(None)
        .create(BufWriter::new(file))
        .with_context(|| format!("cannot start {}", path.display()))?;
    let action_schema = writer.add_schema(
        ACTION_TYPE,
        "ros2msg",
        definition(include_str!("../../msg/Action.msg")).as_bytes(),
    )?;
    let diag_schema = writer.add_schema(
        DIAGNOSTICS_TYPE,
        "ros2msg",
        definition(include_str!("../../msg/CacheDiagnostics.msg")).as_bytes(),
    )?;
    let metadata = BTreeMap::from([("offered_qos_profiles".to_string(), String::new())]);
    let mut topics = Vec::new();
    let (mut start, mut end) = (u64::MAX, 0u64);
    for run in runs {
        let run_name = run.spec.name();
        let action_topic = format!("/replay/{run_name}/action");
        let diag_topic = format!("/replay/{run_name}/cache_diagnostics");
        let action_channel = writer.add_channel(action_schema, &action_topic, "cdr", &metadata)?;
        let diag_channel = writer.add_channel(diag_schema, &diag_topic, "cdr", &metadata)?;
        let mut actions = 0u64;
        for (sequence, step) in run.steps.iter().enumerate() {
            let header = |channel_id| mcap::records::MessageHeader {
                channel_id,
                sequence: sequence as u32,
                log_time: step.log_time,
                publish_time: step.log_time,
            };
            if let Some(action) = step.record.action_msg(0) {
                writer.write_to_known_channel(&header(action_channel), &to_cdr(&action)?)?;
                actions += 1;
            }
            let diag = step.record.diagnostics_msg();
            writer.write_to_known_channel(&header(diag_channel), &to_cdr(&diag)?)?;
            start = start.min(step.log_time);
            end = end.max(step.log_time);
        }
        let counts = [
            (action_topic, ACTION_TYPE, actions),
            (diag_topic, DIAGNOSTICS_TYPE, run.steps.len() as u64),
        ];
        for (topic, msgtype, count) in counts {
            topics.push(TopicCount {
                topic,
                msgtype,
                count,
            });
        }
    }
    writer
        .finish()
        .with_context(|| format!("cannot finish {}", path.display()))?;
    let start = if start == u64::MAX { 0 } else { start };
    let meta = dir.join("metadata.yaml");
    std::fs::write(&meta, metadata_yaml(&name, &topics, start, end))
        .with_context(|| format!("cannot write {}", meta.display()))?;
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn definitions_name_their_dependencies() {
        let d = definition(include_str!("../../msg/Action.msg"));
        assert!(d.starts_with("# One action"));
        assert!(d.contains("\nuint32[7] token_ids\n"));
        assert!(d.contains(&format!("{SEPARATOR}\nMSG: std_msgs/Header\n")));
        assert!(d.ends_with("int32 sec\nuint32 nanosec\n"));
    }
}
