//! The chosen topics of a bag as decoded events, in bag order.

use image::RgbImage;
use serde::Deserialize;

use super::topics::Topics;
use super::{from_cdr, Bag, BagError, RawMessage, IMAGE_TYPE, JOINT_STATE_TYPE, STRING_TYPE};
use crate::msgs::{CompressedImage, Header, Image, JointState, StringMsg};
use crate::runtime::image::{decode_compressed, decode_image};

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
