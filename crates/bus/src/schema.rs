//! JSON Schemas of the message types: the text that goes into MCAP channels and into the
//! checked-in `schemas/*.json` (a test keeps the two identical).

use crate::msg::{
    BusMessage, Cognitive, Decision, DoeRequest, Forecast, Meas, PlantApproval, PlantCmd,
    PlantStatus, PosteriorReply, Pred, RetrainRequest, TrainerStatus, TwinStatus,
};

/// The JSON Schema of `T`, pretty-printed, with a trailing newline.
pub fn schema_text<T: BusMessage>() -> String {
    let schema = schemars::schema_for!(T);
    // A schema is plain JSON data; serialising it cannot fail.
    let mut s = serde_json::to_string_pretty(&schema).unwrap_or_default();
    s.push('\n');
    s
}

/// One message type's schema, for tables over all of them.
#[derive(Debug, Clone)]
pub struct SchemaEntry {
    /// [`BusMessage::NAME`].
    pub name: &'static str,
    /// [`BusMessage::TOPIC`].
    pub topic: &'static str,
    /// The schema text.
    pub text: String,
}

fn entry<T: BusMessage>() -> SchemaEntry {
    SchemaEntry {
        name: T::NAME,
        topic: T::TOPIC,
        text: schema_text::<T>(),
    }
}

/// Every message type's schema, in a fixed order.
pub fn all() -> Vec<SchemaEntry> {
    vec![
        entry::<Meas>(),
        entry::<PlantCmd>(),
        entry::<PlantApproval>(),
        entry::<PlantStatus>(),
        entry::<DoeRequest>(),
        entry::<Pred>(),
        entry::<Forecast>(),
        entry::<Cognitive>(),
        entry::<RetrainRequest>(),
        entry::<PosteriorReply>(),
        entry::<TrainerStatus>(),
        entry::<TwinStatus>(),
        entry::<Decision>(),
    ]
}

/// The schema of what is *published* (put) on a topic, if the topic carries JSON puts. The
/// one queryable carries no JSON puts: a put on `twin/posterior` is safetensors bytes. (A
/// DoE request has no key of its own: it travels in a retrain request.)
pub fn for_put_topic(topic: &str) -> Option<SchemaEntry> {
    Some(match topic {
        "plant/meas" => entry::<Meas>(),
        "plant/cmd" => entry::<PlantCmd>(),
        "plant/approval" => entry::<PlantApproval>(),
        "plant/status" => entry::<PlantStatus>(),
        "twin/pred" => entry::<Pred>(),
        "twin/forecast" => entry::<Forecast>(),
        "twin/cognitive" => entry::<Cognitive>(),
        "twin/retrain" => entry::<RetrainRequest>(),
        "twin/status" => entry::<TwinStatus>(),
        "twin/decision" => entry::<Decision>(),
        "trainer/status" => entry::<TrainerStatus>(),
        _ => return None,
    })
}

/// Check that a payload on `topic` decodes as that topic's type (for the recorder, which
/// keeps bytes but sorts valid from invalid). `None` if the topic has no JSON type.
pub fn check_put_payload(topic: &str, payload: &[u8]) -> Option<Result<(), crate::DecodeError>> {
    use crate::codec::decode;
    Some(match topic {
        "plant/meas" => decode::<Meas>(payload).map(drop),
        "plant/cmd" => decode::<PlantCmd>(payload).map(drop),
        "plant/approval" => decode::<PlantApproval>(payload).map(drop),
        "plant/status" => decode::<PlantStatus>(payload).map(drop),
        "twin/pred" => decode::<Pred>(payload).map(drop),
        "twin/forecast" => decode::<Forecast>(payload).map(drop),
        "twin/cognitive" => decode::<Cognitive>(payload).map(drop),
        "twin/retrain" => decode::<RetrainRequest>(payload).map(drop),
        "twin/status" => decode::<TwinStatus>(payload).map(drop),
        "twin/decision" => decode::<Decision>(payload).map(drop),
        "trainer/status" => decode::<TrainerStatus>(payload).map(drop),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_unique_and_schemas_are_json() {
        let all = all();
        let mut names: Vec<_> = all.iter().map(|e| e.name).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), all.len());
        for e in &all {
            let v: serde_json::Value = serde_json::from_str(&e.text).unwrap();
            assert_eq!(v["type"], "object", "{}", e.name);
            assert!(
                v["required"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|r| r == "schema_version"),
                "{} lacks a required schema_version",
                e.name
            );
        }
    }
}
