//! Reading recorded camera frames and instructions from a rosbag2 bag (a directory with
//! `metadata.yaml`) or a bare `.mcap` file: MCAP storage, CDR payloads.
//!
//! Messages are taken in file order (the order the recorder wrote them). Faults are typed so
//! that replay can stop, say what went wrong and where, and still report what came before.

use std::fs::File;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use byteorder::{BigEndian, LittleEndian};
use image::RgbImage;
use memmap2::Mmap;
use serde::Deserialize;
use thiserror::Error;
use yaml_rust2::YamlLoader;

use crate::msgs::{CompressedImage, Header, Image, JointState, StringMsg};
use crate::runtime::image::{decode_compressed, decode_image, DecodeError};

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

/// Which topics replay reads.
#[derive(Debug, Clone)]
pub struct Topics {
    pub image: String,
    pub image_type: String,
    /// `None`: the bag has no instruction topic; the fixed `--instruction` applies throughout.
    pub instruction: Option<String>,
    /// OpenVLA-OFT's wrist camera: topic and type.
    pub wrist: Option<(String, String)>,
    /// OpenVLA-OFT's proprio (sensor_msgs/JointState, as the node takes it).
    pub proprio: Option<String>,
}

/// The OpenVLA-OFT inputs replay reads beside the camera, when the checkpoint takes them.
#[derive(Debug, Clone, Copy, Default)]
pub struct OftTopics<'a> {
    pub wrist: Option<&'a str>,
    pub proprio: Option<&'a str>,
}

/// Picks the image topic (the one asked for, else the only Image/CompressedImage topic that
/// is not the wrist camera's) and checks the instruction and OpenVLA-OFT topics.
pub fn choose_topics(
    topics: &[TopicInfo],
    image_topic: Option<&str>,
    instruction_topic: &str,
    have_fixed_instruction: bool,
    oft: OftTopics,
) -> Result<Topics, BagError> {
    let is_image = |t: &TopicInfo| {
        (t.msgtype == IMAGE_TYPE || t.msgtype == COMPRESSED_TYPE)
            && Some(t.topic.as_str()) != oft.wrist
    };
    let listing = || {
        let all: Vec<String> = topics
            .iter()
            .map(|t| format!("{} [{}]", t.topic, t.msgtype))
            .collect();
        if all.is_empty() {
            "none".to_string()
        } else {
            all.join(", ")
        }
    };
    let image = match image_topic {
        Some(name) => {
            let mut on_topic = topics.iter().filter(|t| t.topic == name);
            let first = on_topic.next().ok_or_else(|| BagError::NoImageTopic {
                wanted: name.to_string(),
                topics: listing(),
            })?;
            // The first type recorded on the topic decides; a later connection of another
            // type is reported where its first message comes.
            if !is_image(first) {
                return Err(BagError::WrongType {
                    topic: name.to_string(),
                    index: 0,
                    found: first.msgtype.clone(),
                    expected: format!("{IMAGE_TYPE} or {COMPRESSED_TYPE}"),
                });
            }
            first.clone()
        }
        None => {
            let images: Vec<&TopicInfo> = topics.iter().filter(|t| is_image(t)).collect();
            match images.as_slice() {
                [one] => (*one).clone(),
                [] => {
                    return Err(BagError::NoImageTopic {
                        wanted: format!("any {IMAGE_TYPE} or {COMPRESSED_TYPE} topic"),
                        topics: listing(),
                    })
                }
                many => {
                    let names: Vec<&str> = many.iter().map(|t| t.topic.as_str()).collect();
                    return Err(BagError::AmbiguousImageTopic(names.join(", ")));
                }
            }
        }
    };
    let instruction = match topics.iter().find(|t| t.topic == instruction_topic) {
        Some(t) if t.msgtype != STRING_TYPE => {
            return Err(BagError::WrongType {
                topic: t.topic.clone(),
                index: 0,
                found: t.msgtype.clone(),
                expected: STRING_TYPE.into(),
            })
        }
        Some(t) => Some(t.topic.clone()),
        None if have_fixed_instruction => None,
        None => {
            return Err(BagError::NoInstruction {
                topic: instruction_topic.to_string(),
            })
        }
    };
    let oft_input = |what, name: &str, types: &[&str]| {
        let t = topics
            .iter()
            .find(|t| t.topic == name)
            .ok_or_else(|| BagError::NoOftInput {
                what,
                topic: name.to_string(),
                topics: listing(),
            })?;
        if !types.contains(&t.msgtype.as_str()) {
            return Err(BagError::WrongType {
                topic: t.topic.clone(),
                index: 0,
                found: t.msgtype.clone(),
                expected: types.join(" or "),
            });
        }
        Ok((t.topic.clone(), t.msgtype.clone()))
    };
    let wrist = oft
        .wrist
        .map(|name| oft_input("a wrist image", name, &[IMAGE_TYPE, COMPRESSED_TYPE]))
        .transpose()?;
    let proprio = oft
        .proprio
        .map(|name| oft_input("proprio", name, &[JOINT_STATE_TYPE]))
        .transpose()?
        .map(|(topic, _)| topic);
    Ok(Topics {
        image: image.topic,
        image_type: image.msgtype,
        instruction,
        wrist,
        proprio,
    })
}

/// One decoded camera frame.
pub struct Frame {
    /// Index among the image topic's messages.
    pub index: u64,
    pub log_time: u64,
    pub header: Header,
    pub image: RgbImage,
}

/// What replay sees, in bag order.
pub enum Event {
    Instruction(String),
    Frame(Frame),
    Wrist(Frame),
    Proprio(JointState),
}

/// Streams the chosen topics as decoded events; `visit` returns `Ok(false)` to stop.
/// Time spent inside `visit` is the caller's; the rest is reading and decoding.
pub fn for_each_event(
    bag: &Bag,
    topics: &Topics,
    max_pixels: u64,
    mut visit: impl FnMut(Event) -> Result<bool, BagError>,
) -> Result<(), BagError> {
    let mut image_index = 0u64;
    let mut wrist_index = 0u64;
    let mut instruction_index = 0u64;
    let mut proprio_index = 0u64;
    let wrist = topics.wrist.as_ref();
    bag.for_each_message(|m| {
        let topic = m.topic;
        if topic == topics.image {
            let frame = image_frame(m, &topics.image_type, &mut image_index, max_pixels)?;
            visit(Event::Frame(frame))
        } else if wrist.is_some_and(|(name, _)| name == topic) {
            let ty = wrist.map_or("", |(_, ty)| ty.as_str());
            visit(Event::Wrist(image_frame(
                m,
                ty,
                &mut wrist_index,
                max_pixels,
            )?))
        } else if topics.instruction.as_deref() == Some(topic) {
            let msg: StringMsg = typed(m, STRING_TYPE, &mut instruction_index)?;
            visit(Event::Instruction(msg.data))
        } else if topics.proprio.as_deref() == Some(topic) {
            visit(Event::Proprio(typed(
                m,
                JOINT_STATE_TYPE,
                &mut proprio_index,
            )?))
        } else {
            Ok(true)
        }
    })
}

/// The next message of a topic, checked to be of `expected` type and decoded from CDR.
fn typed<'de, T: Deserialize<'de>>(
    m: &RawMessage<'de>,
    expected: &str,
    counter: &mut u64,
) -> Result<T, BagError> {
    let index = *counter;
    *counter += 1;
    if m.msgtype != expected {
        return Err(BagError::WrongType {
            topic: m.topic.to_string(),
            index,
            found: m.msgtype.to_string(),
            expected: expected.to_string(),
        });
    }
    from_cdr(m.data).map_err(|reason| BagError::Cdr {
        topic: m.topic.to_string(),
        index,
        msgtype: m.msgtype.to_string(),
        reason,
    })
}

/// A camera message (Image or CompressedImage, as chosen) decoded to RGB.
fn image_frame(
    m: &RawMessage,
    image_type: &str,
    counter: &mut u64,
    max_pixels: u64,
) -> Result<Frame, BagError> {
    let index = *counter;
    let decode_err = |reason| BagError::Decode {
        topic: m.topic.to_string(),
        index,
        reason,
    };
    // choose_topics admits only the two image types.
    let (header, image) = if image_type == IMAGE_TYPE {
        let msg: Image = typed(m, image_type, counter)?;
        let image = decode_image(&msg, max_pixels).map_err(decode_err)?;
        (msg.header, image)
    } else {
        let msg: CompressedImage = typed(m, image_type, counter)?;
        let image = decode_compressed(&msg, max_pixels).map_err(decode_err)?;
        (msg.header, image)
    };
    Ok(Frame {
        index,
        log_time: m.log_time,
        header,
        image,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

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

    fn topic(name: &str, msgtype: &str) -> TopicInfo {
        TopicInfo {
            topic: name.into(),
            msgtype: msgtype.into(),
            count: 1,
        }
    }

    #[test]
    fn topic_choice() {
        let both = [
            topic("/cam", IMAGE_TYPE),
            topic("/cam/compressed", COMPRESSED_TYPE),
            topic("/vla/instruction", STRING_TYPE),
        ];
        assert!(matches!(
            choose_topics(&both, None, "/vla/instruction", false, OftTopics::default()),
            Err(BagError::AmbiguousImageTopic(_))
        ));
        let t = choose_topics(
            &both,
            Some("/cam/compressed"),
            "/vla/instruction",
            false,
            OftTopics::default(),
        )
        .unwrap();
        assert_eq!(
            (t.image.as_str(), t.image_type.as_str()),
            ("/cam/compressed", COMPRESSED_TYPE)
        );
        assert_eq!(t.instruction.as_deref(), Some("/vla/instruction"));
        let wrong = choose_topics(
            &both,
            Some("/vla/instruction"),
            "/vla/instruction",
            false,
            OftTopics::default(),
        )
        .unwrap_err();
        assert_eq!(wrong.kind(), "wrong_message_type");
        let none = choose_topics(
            &both[2..],
            None,
            "/vla/instruction",
            false,
            OftTopics::default(),
        )
        .unwrap_err();
        assert_eq!(none.kind(), "no_image_topic");
        assert!(
            none.to_string()
                .contains("/vla/instruction [std_msgs/msg/String]"),
            "{none}"
        );
        let no_text = choose_topics(
            &both[..1],
            None,
            "/vla/instruction",
            false,
            OftTopics::default(),
        )
        .unwrap_err();
        assert_eq!(no_text.kind(), "no_instruction");
        assert!(choose_topics(
            &both[..1],
            None,
            "/vla/instruction",
            true,
            OftTopics::default()
        )
        .unwrap()
        .instruction
        .is_none());
    }

    #[test]
    fn oft_topics_beside_the_camera() {
        let two = [
            topic("/cam", IMAGE_TYPE),
            topic("/wrist", IMAGE_TYPE),
            topic("/proprio", JOINT_STATE_TYPE),
            topic("/vla/instruction", STRING_TYPE),
        ];
        let oft = OftTopics {
            wrist: Some("/wrist"),
            proprio: Some("/proprio"),
        };
        // The wrist camera is not a candidate for the main image topic.
        let t = choose_topics(&two, None, "/vla/instruction", false, oft).unwrap();
        assert_eq!(t.image, "/cam");
        assert_eq!(t.wrist, Some(("/wrist".into(), IMAGE_TYPE.into())));
        assert_eq!(t.proprio.as_deref(), Some("/proprio"));
        let missing = OftTopics {
            proprio: Some("/joint_states"),
            ..oft
        };
        let e = choose_topics(&two, None, "/vla/instruction", false, missing).unwrap_err();
        assert_eq!(e.kind(), "no_oft_input");
        assert!(
            e.to_string().contains("takes proprio: topic /joint_states"),
            "{e}"
        );
        let wrong = OftTopics {
            proprio: Some("/cam"),
            ..oft
        };
        let e = choose_topics(&two, None, "/vla/instruction", false, wrong).unwrap_err();
        assert_eq!(e.kind(), "wrong_message_type");
    }
}
