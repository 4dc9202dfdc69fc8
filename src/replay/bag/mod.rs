//! Reading recorded camera frames and instructions from a rosbag2 bag (a directory with
//! `metadata.yaml`) or a bare `.mcap` file: MCAP storage, CDR payloads.
//!
//! Messages are taken in file order (the order the recorder wrote them). Faults are typed so
//! that replay can stop, say what went wrong and where, and still report what came before.

use std::fs::File;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use byteorder::{BigEndian, LittleEndian};
use memmap2::Mmap;
use serde::Deserialize;
use thiserror::Error;
use yaml_rust2::YamlLoader;

use crate::runtime::image::DecodeError;

mod events;
mod topics;
pub mod write;

pub use events::{for_each_event, Event, Frame};
pub use topics::{choose_topics, OftTopics, Topics};

pub const IMAGE_TYPE: &str = "sensor_msgs/msg/Image";
pub const COMPRESSED_TYPE: &str = "sensor_msgs/msg/CompressedImage";
pub const STRING_TYPE: &str = "std_msgs/msg/String";
pub const JOINT_STATE_TYPE: &str = "sensor_msgs/msg/JointState";

/// Everything that can be wrong with a bag, each with what is needed to say so plainly.
#[derive(Debug, Error)]
pub enum BagError {
    #[error("cannot open bag {path}: {reason}")]
    Open { path: PathBuf, reason: String },
    #[error("{path}: storage {storage:?} is not supported (only mcap and sqlite3)")]
    UnsupportedStorage { path: PathBuf, storage: String },
    #[error("{file}: damaged or truncated MCAP after {messages} messages: {reason}")]
    Corrupt {
        file: PathBuf,
        messages: u64,
        reason: String,
    },
    #[error("no image topic in the bag (looked for {wanted}); topics: {topics}")]
    NoImageTopic { wanted: String, topics: String },
    #[error("several image topics ({0}): choose one with --image-topic")]
    AmbiguousImageTopic(String),
    #[error("no instruction: topic {topic} is not in the bag and --instruction is not given")]
    NoInstruction { topic: String },
    #[error("this OpenVLA-OFT checkpoint takes {what}: topic {topic} is not in the bag; topics: {topics}")]
    NoOftInput {
        what: &'static str,
        topic: String,
        topics: String,
    },
    #[error("message {index} on {topic} has type {found:?}, expected {expected}")]
    WrongType {
        topic: String,
        index: u64,
        found: String,
        expected: String,
    },
    #[error("message {index} on {topic} ({msgtype}): bad CDR payload: {reason}")]
    Cdr {
        topic: String,
        index: u64,
        msgtype: String,
        reason: String,
    },
    /// The decode error is part of the message, not a source, so it is said once.
    #[error("image {index} on {topic}: {reason}")]
    Decode {
        topic: String,
        index: u64,
        reason: DecodeError,
    },
}

impl BagError {
    /// A short stable name for reports.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Open { .. } => "open",
            Self::UnsupportedStorage { .. } => "unsupported_storage",
            Self::Corrupt { .. } => "corrupt_or_truncated",
            Self::NoImageTopic { .. } => "no_image_topic",
            Self::AmbiguousImageTopic(_) => "ambiguous_image_topic",
            Self::NoInstruction { .. } => "no_instruction",
            Self::NoOftInput { .. } => "no_oft_input",
            Self::WrongType { .. } => "wrong_message_type",
            Self::Cdr { .. } => "bad_cdr",
            Self::Decode {
                reason: DecodeError::UnknownFormat(_),
                ..
            } => "unknown_compression",
            Self::Decode { .. } => "bad_image",
        }
    }
}

/// One topic as the bag declares it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicInfo {
    pub topic: String,
    pub msgtype: String,
    pub count: u64,
}

/// How a bag stores its messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Storage {
    Mcap,
    /// rosbag2's sqlite3 storage (`.db3`).
    Sqlite3,
}

/// One stored message, as the storage gives it.
pub struct RawMessage<'a> {
    pub topic: &'a str,
    pub msgtype: &'a str,
    pub log_time: u64,
    pub data: &'a [u8],
}

/// The storage files of a bag, in order.
#[derive(Debug, Clone)]
pub struct Bag {
    pub path: PathBuf,
    pub storage: Storage,
    pub files: Vec<PathBuf>,
}

impl Bag {
    /// A rosbag2 directory (its `metadata.yaml` names the storage and the files) or a bare
    /// `.mcap` or `.db3` file.
    pub fn open(path: &Path) -> Result<Self, BagError> {
        let open_err = |reason: String| BagError::Open {
            path: path.to_path_buf(),
            reason,
        };
        if path.is_file() {
            let storage = match path.extension() {
                Some(e) if e == "db3" => Storage::Sqlite3,
                _ => Storage::Mcap,
            };
            return Ok(Self {
                path: path.to_path_buf(),
                storage,
                files: vec![path.to_path_buf()],
            });
        }
        let meta_path = path.join("metadata.yaml");
        let text = std::fs::read_to_string(&meta_path).map_err(|e| {
            open_err(format!(
                "not an .mcap or .db3 file, and {}: {e}",
                meta_path.display()
            ))
        })?;
        let docs = YamlLoader::load_from_str(&text)
            .map_err(|e| open_err(format!("metadata.yaml: {e}")))?;
        let info = docs
            .first()
            .map(|d| &d["rosbag2_bagfile_information"])
            .filter(|i| !i.is_badvalue())
            .ok_or_else(|| open_err("metadata.yaml has no rosbag2_bagfile_information".into()))?;
        let storage = match info["storage_identifier"].as_str().unwrap_or("") {
            "mcap" => Storage::Mcap,
            "sqlite3" => Storage::Sqlite3,
            other => {
                return Err(BagError::UnsupportedStorage {
                    path: path.to_path_buf(),
                    storage: other.to_string(),
                })
            }
        };
        let compression = info["compression_mode"].as_str().unwrap_or("");
        if !compression.is_empty() && !compression.eq_ignore_ascii_case("none") {
            return Err(open_err(format!(
                "rosbag2 {compression} compression ({}) is not supported; decompress the bag first (MCAP chunk compression is fine)",
                info["compression_format"].as_str().unwrap_or("?")
            )));
        }
        let files: Vec<PathBuf> = info["relative_file_paths"]
            .as_vec()
            .map(|v| {
                v.iter()
                    .filter_map(|f| f.as_str())
                    .map(|f| path.join(f))
                    .collect()
            })
            .unwrap_or_default();
        if files.is_empty() {
            return Err(open_err(
                "metadata.yaml lists no relative_file_paths".into(),
            ));
        }
        Ok(Self {
            path: path.to_path_buf(),
            storage,
            files,
        })
    }

    fn map(file: &Path) -> Result<Mmap, BagError> {
        let open_err = |e: std::io::Error| BagError::Open {
            path: file.to_path_buf(),
            reason: e.to_string(),
        };
        let f = File::open(file).map_err(open_err)?;
        // SAFETY: the map is read-only and lives only while this file is read; a bag changed
        // by another process meanwhile is outside what replay supports.
        unsafe { Mmap::map(&f) }.map_err(open_err)
    }

    /// Calls `visit` with every message in storage order (the order the recorder wrote
    /// them); stops at the first damaged record (returned as `Err`) or when `visit` returns
    /// `Ok(false)`.
    pub fn for_each_message(
        &self,
        mut visit: impl FnMut(&RawMessage) -> Result<bool, BagError>,
    ) -> Result<(), BagError> {
        let mut messages = 0u64;
        for file in &self.files {
            let go_on = match self.storage {
                Storage::Mcap => Self::mcap_messages(file, &mut messages, &mut visit)?,
                Storage::Sqlite3 => Self::sqlite_messages(file, &mut messages, &mut visit)?,
            };
            if !go_on {
                break;
            }
        }
        Ok(())
    }

    fn mcap_messages(
        file: &Path,
        messages: &mut u64,
        visit: &mut impl FnMut(&RawMessage) -> Result<bool, BagError>,
    ) -> Result<bool, BagError> {
        let map = Self::map(file)?;
        let corrupt = |messages, e: mcap::McapError| BagError::Corrupt {
            file: file.to_path_buf(),
            messages,
            reason: e.to_string(),
        };
        let stream = mcap::MessageStream::new(&map).map_err(|e| corrupt(*messages, e))?;
        for message in stream {
            let m = message.map_err(|e| corrupt(*messages, e))?;
            *messages += 1;
            let raw = RawMessage {
                topic: &m.channel.topic,
                msgtype: m.channel.schema.as_ref().map_or("", |s| s.name.as_str()),
                log_time: m.log_time,
                data: &m.data,
            };
            if !visit(&raw)? {
                return Ok(false);
            }
        }
        Ok(true)
    }

    fn sqlite_messages(
        file: &Path,
        messages: &mut u64,
        visit: &mut impl FnMut(&RawMessage) -> Result<bool, BagError>,
    ) -> Result<bool, BagError> {
        let corrupt = |messages, e: rusqlite::Error| BagError::Corrupt {
            file: file.to_path_buf(),
            messages,
            reason: e.to_string(),
        };
        if !file.is_file() {
            return Err(BagError::Open {
                path: file.to_path_buf(),
                reason: "no such file".into(),
            });
        }
        let db =
            rusqlite::Connection::open_with_flags(file, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)
                .map_err(|e| corrupt(*messages, e))?;
        let mut query = db
            .prepare(
                "SELECT topics.name, topics.type, messages.timestamp, messages.data \
                 FROM messages JOIN topics ON messages.topic_id = topics.id ORDER BY messages.id",
            )
            .map_err(|e| corrupt(*messages, e))?;
        let mut rows = query.query([]).map_err(|e| corrupt(*messages, e))?;
        while let Some(row) = rows.next().map_err(|e| corrupt(*messages, e))? {
            let field = |e| corrupt(*messages, e);
            let topic: String = row.get(0).map_err(field)?;
            let msgtype: String = row.get(1).map_err(field)?;
            let log_time: i64 = row.get(2).map_err(field)?;
            let data = row
                .get_ref(3)
                .and_then(|v| Ok(v.as_blob()?))
                .map_err(field)?;
            *messages += 1;
            let raw = RawMessage {
                topic: &topic,
                msgtype: &msgtype,
                log_time: log_time.max(0) as u64,
                data,
            };
            if !visit(&raw)? {
                return Ok(false);
            }
        }
        Ok(true)
    }

    /// The topics with their types and message counts, as far as the bag can be read, and
    /// the fault that ended the scan early, if any.
    pub fn scan(&self) -> (Vec<TopicInfo>, Option<BagError>) {
        let mut topics: Vec<TopicInfo> = Vec::new();
        let result = self.for_each_message(|m| {
            match topics
                .iter_mut()
                .find(|t| t.topic == m.topic && t.msgtype == m.msgtype)
            {
                Some(t) => t.count += 1,
                None => topics.push(TopicInfo {
                    topic: m.topic.to_string(),
                    msgtype: m.msgtype.to_string(),
                    count: 1,
                }),
            }
            Ok(true)
        });
        (topics, result.err())
    }
}

/// Decodes a CDR payload (4-byte encapsulation header, then the body).
pub fn from_cdr<'de, T: Deserialize<'de>>(data: &'de [u8]) -> Result<T, String> {
    let (header, body) = data
        .split_at_checked(4)
        .ok_or("shorter than the CDR header")?;
    let decoded = match header[..2] {
        [0x00, 0x01] | [0x00, 0x03] => cdr_encoding::from_bytes::<T, LittleEndian>(body),
        [0x00, 0x00] | [0x00, 0x02] => cdr_encoding::from_bytes::<T, BigEndian>(body),
        _ => {
            return Err(format!(
                "unknown CDR encapsulation {:02x}{:02x}",
                header[0], header[1]
            ))
        }
    };
    decoded.map(|(value, _)| value).map_err(|e| e.to_string())
}

/// Encodes a message as little-endian CDR with its encapsulation header.
pub fn to_cdr<T: serde::Serialize>(value: &T) -> Result<Vec<u8>> {
    let body = cdr_encoding::to_vec::<T, LittleEndian>(value).context("CDR encoding failed")?;
    let mut out = Vec::with_capacity(body.len() + 4);
    out.extend_from_slice(&[0x00, 0x01, 0x00, 0x00]);
    out.extend_from_slice(&body);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::StringMsg;

    #[test]
    fn cdr_round_trip_and_bad_headers() {
        let msg = StringMsg {
            data: "pick up the cup".into(),
        };
        let bytes = to_cdr(&msg).unwrap();
        assert_eq!(&bytes[..4], &[0, 1, 0, 0]);
        assert_eq!(from_cdr::<StringMsg>(&bytes).unwrap(), msg);
        assert!(from_cdr::<StringMsg>(&bytes[..2])
            .unwrap_err()
            .contains("shorter"));
        let mut odd = bytes.clone();
        odd[1] = 0x7f;
        assert!(from_cdr::<StringMsg>(&odd)
            .unwrap_err()
            .contains("encapsulation"));
        assert!(from_cdr::<StringMsg>(&bytes[..9]).is_err());
    }

    /// Recorders compress MCAP chunks (ros2 bag's default is zstd): a bag written that way
    /// by the mcap crate reads back, in order.
    #[test]
    fn zstd_and_lz4_chunks_read_back() {
        for compression in [mcap::Compression::Zstd, mcap::Compression::Lz4] {
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("c.mcap");
            let mut w = mcap::WriteOptions::new()
                .compression(Some(compression))
                .create(std::io::BufWriter::new(File::create(&path).unwrap()))
                .unwrap();
            let schema = w
                .add_schema(STRING_TYPE, "ros2msg", b"string data")
                .unwrap();
            let channel = w
                .add_channel(schema, "/vla/instruction", "cdr", &Default::default())
                .unwrap();
            for (i, text) in ["one", "two"].iter().enumerate() {
                let header = mcap::records::MessageHeader {
                    channel_id: channel,
                    sequence: i as u32,
                    log_time: i as u64,
                    publish_time: i as u64,
                };
                let data = to_cdr(&StringMsg {
                    data: text.to_string(),
                })
                .unwrap();
                w.write_to_known_channel(&header, &data).unwrap();
            }
            w.finish().unwrap();
            drop(w);
            let bag = Bag::open(&path).unwrap();
            let mut got = Vec::new();
            bag.for_each_message(|m| {
                assert_eq!((m.topic, m.msgtype), ("/vla/instruction", STRING_TYPE));
                got.push(from_cdr::<StringMsg>(m.data).unwrap().data);
                Ok(true)
            })
            .unwrap();
            assert_eq!(got, ["one", "two"], "{compression:?}");
        }
    }
}
