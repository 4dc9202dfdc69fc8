//! Writes camera episodes as a bare MCAP bag that replay reads: each episode's instruction
//! (std_msgs/String) then its frames (sensor_msgs/Image, rgb8), stamped a control period
//! apart. The simulator's expert episodes become a bag this way, so calibration on the
//! simulator goes through exactly the path a recorded bag does.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use anyhow::{Context, Result};
use image::RgbImage;

use super::{to_cdr, IMAGE_TYPE, STRING_TYPE};
use crate::msgs::{Header, Image, StringMsg, Time};

/// One episode: its instruction and frames.
pub struct Episode {
    pub instruction: String,
    pub frames: Vec<RgbImage>,
}

/// sensor_msgs/Image's definition (its Header's dependencies apart).
pub(crate) const IMAGE_DEFINITION: &str = "std_msgs/Header header\nuint32 height\nuint32 width\n\
    string encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n";
const STRING_DEFINITION: &str = "string data\n";
/// The bag's control period: 10 Hz.
const PERIOD_NS: u64 = 100_000_000;
/// The first stamp: 1 s, so that no stamp is zero.
const START_NS: u64 = 1_000_000_000;

fn image(frame: &RgbImage, stamp_ns: u64) -> Image {
    let (width, height) = frame.dimensions();
    Image {
        header: Header {
            stamp: Time::from_nanos(stamp_ns as i64),
            frame_id: "camera".into(),
        },
        height,
        width,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: width * 3,
        data: frame.as_raw().clone(),
    }
}

/// Writes `episodes` to `path` (an `.mcap` file) on `image_topic` and `instruction_topic`.
pub fn write_episodes(
    path: &Path,
    episodes: &[Episode],
    image_topic: &str,
    instruction_topic: &str,
) -> Result<()> {
    let file = File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let mut writer = mcap::WriteOptions::new()
        .profile("ros2")
        .library("gated_vla")
        .create(BufWriter::new(file))
        .with_context(|| format!("cannot start {}", path.display()))?;
    let metadata = BTreeMap::new();
    let image_schema = writer.add_schema(IMAGE_TYPE, "ros2msg", IMAGE_DEFINITION.as_bytes())?;
    let text_schema = writer.add_schema(STRING_TYPE, "ros2msg", STRING_DEFINITION.as_bytes())?;
    let images = writer.add_channel(image_schema, image_topic, "cdr", &metadata)?;
    let texts = writer.add_channel(text_schema, instruction_topic, "cdr", &metadata)?;
    let mut t = START_NS;
    let mut sequence = 0u32;
    let mut put = |writer: &mut mcap::Writer<_>, channel_id, t, data: &[u8]| -> Result<()> {
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence,
            log_time: t,
            publish_time: t,
        };
        sequence += 1;
        writer.write_to_known_channel(&header, data)?;
        Ok(())
    };
    for episode in episodes {
        let text = StringMsg {
            data: episode.instruction.clone(),
        };
        put(&mut writer, texts, t, &to_cdr(&text)?)?;
        for frame in &episode.frames {
            t += PERIOD_NS;
            put(&mut writer, images, t, &to_cdr(&image(frame, t))?)?;
        }
    }
    writer
        .finish()
        .with_context(|| format!("cannot finish {}", path.display()))?;
    Ok(())
}
