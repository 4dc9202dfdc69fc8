//! The output bag: a rosbag2 directory (metadata.yaml + one MCAP file) holding, per run,
//! the Action and CacheDiagnostics messages the node would have published (derived from the
//! step records as the node derives them; no Action where the guard refused one), under
//! `/replay/<run>/action` and `/replay/<run>/cache_diagnostics`, stamped with the input
//! frames' log times; with `--overlays`, each step's cache overlay (sensor_msgs/Image, rgb8)
//! under `/replay/<run>/overlay`. Schemas carry the definitions as ros2msg, so readers such
//! as `rosbags` need nothing registered beforehand.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use super::bag::write::IMAGE_DEFINITION;
use super::bag::{to_cdr, IMAGE_TYPE};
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

/// The output bag while it is written: a replay with overlays streams them in as the steps
/// run, then every run's actions and diagnostics go in at the end.
pub struct OutBag {
    dir: PathBuf,
    name: String,
    writer: mcap::Writer<BufWriter<File>>,
    schemas: BTreeMap<&'static str, u16>,
    topics: Vec<(TopicCount, u16)>,
    start: u64,
    end: u64,
}

/// A topic of the bag, as [`OutBag::topic`] gives it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TopicId(usize);

impl OutBag {
    /// Starts `dir` (which must not hold a bag yet).
    pub fn create(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let name = format!(
            "{}_0.mcap",
            dir.file_name().and_then(|n| n.to_str()).unwrap_or("replay")
        );
        let path = dir.join(&name);
        let file =
            File::create(&path).with_context(|| format!("cannot create {}", path.display()))?;
        let writer = mcap::WriteOptions::new()
            .profile("ros2")
            .library("gated_vla replay")
            .compression(None)
            .create(BufWriter::new(file))
            .with_context(|| format!("cannot start {}", path.display()))?;
        let mut bag = Self {
            dir: dir.to_path_buf(),
            name,
            writer,
            schemas: BTreeMap::new(),
            topics: Vec::new(),
            start: u64::MAX,
            end: 0,
        };
        // The node's two types first, as a bag without overlays always had them.
        bag.schema(ACTION_TYPE)?;
        bag.schema(DIAGNOSTICS_TYPE)?;
        Ok(bag)
    }

    fn schema(&mut self, msgtype: &'static str) -> Result<u16> {
        if let Some(&id) = self.schemas.get(msgtype) {
            return Ok(id);
        }
        let main = match msgtype {
            ACTION_TYPE => include_str!("../../msg/Action.msg"),
            DIAGNOSTICS_TYPE => include_str!("../../msg/CacheDiagnostics.msg"),
            IMAGE_TYPE => IMAGE_DEFINITION,
            other => anyhow::bail!("the output bag has no definition of {other}"),
        };
        let id = self
            .writer
            .add_schema(msgtype, "ros2msg", definition(main).as_bytes())?;
        self.schemas.insert(msgtype, id);
        Ok(id)
    }

    /// A new topic of type `msgtype`.
    pub fn topic(&mut self, topic: String, msgtype: &'static str) -> Result<TopicId> {
        let schema = self.schema(msgtype)?;
        let metadata = BTreeMap::from([("offered_qos_profiles".to_string(), String::new())]);
        let channel = self.writer.add_channel(schema, &topic, "cdr", &metadata)?;
        let count = TopicCount {
            topic,
            msgtype,
            count: 0,
        };
        self.topics.push((count, channel));
        Ok(TopicId(self.topics.len() - 1))
    }

    /// A message on `topic`, logged at `log_time` (the input frame's), numbered in turn.
    pub fn message(&mut self, topic: TopicId, log_time: u64, cdr: &[u8]) -> Result<()> {
        let sequence = self.topics[topic.0].0.count as usize;
        self.message_at(topic, sequence, log_time, cdr)
    }

    /// Every run's Action and CacheDiagnostics messages.
    pub fn add_runs(&mut self, runs: &[RunResult]) -> Result<()> {
        for run in runs {
            let name = run.spec.name();
            let actions = self.topic(format!("/replay/{name}/action"), ACTION_TYPE)?;
            let diags = self.topic(
                format!("/replay/{name}/cache_diagnostics"),
                DIAGNOSTICS_TYPE,
            )?;
            for (sequence, step) in run.steps.iter().enumerate() {
                // Numbered by step: a refused action leaves a gap.
                if let Some(action) = step.record.action_msg(0) {
                    self.message_at(actions, sequence, step.log_time, &to_cdr(&action)?)?;
                }
                let diag = step.record.diagnostics_msg(None);
                self.message_at(diags, sequence, step.log_time, &to_cdr(&diag)?)?;
            }
        }
        Ok(())
    }

    fn message_at(
        &mut self,
        topic: TopicId,
        sequence: usize,
        log_time: u64,
        cdr: &[u8],
    ) -> Result<()> {
        let (count, channel) = &mut self.topics[topic.0];
        let header = mcap::records::MessageHeader {
            channel_id: *channel,
            sequence: sequence as u32,
            log_time,
            publish_time: log_time,
        };
        self.writer.write_to_known_channel(&header, cdr)?;
        count.count += 1;
        self.start = self.start.min(log_time);
        self.end = self.end.max(log_time);
        Ok(())
    }

    /// Ends the MCAP file and writes metadata.yaml; returns the MCAP file's path.
    pub fn finish(mut self) -> Result<PathBuf> {
        let path = self.dir.join(&self.name);
        self.writer
            .finish()
            .with_context(|| format!("cannot finish {}", path.display()))?;
        let start = if self.start == u64::MAX {
            0
        } else {
            self.start
        };
        let topics: Vec<TopicCount> = self.topics.into_iter().map(|(t, _)| t).collect();
        let meta = self.dir.join("metadata.yaml");
        std::fs::write(&meta, metadata_yaml(&self.name, &topics, start, self.end))
            .with_context(|| format!("cannot write {}", meta.display()))?;
        Ok(path)
    }
}

/// Removes a previous output bag (only the files a replay writes) so a new one can be made.
pub fn clear(dir: &Path) -> Result<()> {
    if !dir.exists() {
        return Ok(());
    }
    for entry in std::fs::read_dir(dir).with_context(|| format!("cannot read {}", dir.display()))? {
        let path = entry?.path();
        let ours = path
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n == "metadata.yaml" || n.ends_with(".mcap"));
        if ours {
            std::fs::remove_file(&path)
                .with_context(|| format!("cannot remove {}", path.display()))?;
        }
    }
    std::fs::remove_dir(dir).with_context(|| {
        format!(
            "{} holds files a replay did not write; not replacing it",
            dir.display()
        )
    })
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
