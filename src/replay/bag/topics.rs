//! Which topics of a bag replay reads: the camera, the instruction, and OpenVLA-OFT's
//! wrist camera and proprio.

use super::{BagError, TopicInfo, COMPRESSED_TYPE, IMAGE_TYPE, JOINT_STATE_TYPE, STRING_TYPE};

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
    let image = match image_topic {
        Some(name) => named_image(topics, name, is_image)?,
        None => only_image(topics, is_image)?,
    };
    let instruction = match topics.iter().find(|t| t.topic == instruction_topic) {
        Some(t) if t.msgtype != STRING_TYPE => return Err(wrong_type(t, STRING_TYPE.into())),
        Some(t) => Some(t.topic.clone()),
        None if have_fixed_instruction => None,
        None => {
            return Err(BagError::NoInstruction {
                topic: instruction_topic.to_string(),
            })
        }
    };
    let wrist = oft
        .wrist
        .map(|name| {
            oft_input(
                topics,
                "a wrist image",
                name,
                &[IMAGE_TYPE, COMPRESSED_TYPE],
            )
        })
        .transpose()?;
    let proprio = oft
        .proprio
        .map(|name| oft_input(topics, "proprio", name, &[JOINT_STATE_TYPE]))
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

/// Every topic of the bag with its type, for the errors that list them.
fn listing(topics: &[TopicInfo]) -> String {
    let all: Vec<String> = topics
        .iter()
        .map(|t| format!("{} [{}]", t.topic, t.msgtype))
        .collect();
    if all.is_empty() {
        "none".to_string()
    } else {
        all.join(", ")
    }
}

fn wrong_type(t: &TopicInfo, expected: String) -> BagError {
    BagError::WrongType {
        topic: t.topic.clone(),
        index: 0,
        found: t.msgtype.clone(),
        expected,
    }
}

/// The image topic the user named. The first type recorded on it decides; a later
/// connection of another type is reported where its first message comes.
fn named_image(
    topics: &[TopicInfo],
    name: &str,
    is_image: impl Fn(&TopicInfo) -> bool,
) -> Result<TopicInfo, BagError> {
    let first = topics
        .iter()
        .find(|t| t.topic == name)
        .ok_or_else(|| BagError::NoImageTopic {
            wanted: name.to_string(),
            topics: listing(topics),
        })?;
    if !is_image(first) {
        return Err(wrong_type(
            first,
            format!("{IMAGE_TYPE} or {COMPRESSED_TYPE}"),
        ));
    }
    Ok(first.clone())
}

/// The bag's one image topic, when the user named none.
fn only_image(
    topics: &[TopicInfo],
    is_image: impl Fn(&TopicInfo) -> bool,
) -> Result<TopicInfo, BagError> {
    let images: Vec<&TopicInfo> = topics.iter().filter(|t| is_image(t)).collect();
    match images.as_slice() {
        [one] => Ok((*one).clone()),
        [] => Err(BagError::NoImageTopic {
            wanted: format!("any {IMAGE_TYPE} or {COMPRESSED_TYPE} topic"),
            topics: listing(topics),
        }),
        many => {
            let names: Vec<&str> = many.iter().map(|t| t.topic.as_str()).collect();
            Err(BagError::AmbiguousImageTopic(names.join(", ")))
        }
    }
}

/// An OpenVLA-OFT input topic the user named, of one of `types`: `(topic, type)`.
fn oft_input(
    topics: &[TopicInfo],
    what: &'static str,
    name: &str,
    types: &[&str],
) -> Result<(String, String), BagError> {
    let t = topics
        .iter()
        .find(|t| t.topic == name)
        .ok_or_else(|| BagError::NoOftInput {
            what,
            topic: name.to_string(),
            topics: listing(topics),
        })?;
    if !types.contains(&t.msgtype.as_str()) {
        return Err(wrong_type(t, types.join(" or ")));
    }
    Ok((t.topic.clone(), t.msgtype.clone()))
}

#[cfg(test)]
mod tests {
    use super::*;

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
