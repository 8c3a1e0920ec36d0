//! A posterior's safetensors header read without its weights: what the dashboard shows of the
//! posterior in force and what the twin logs of one it serves.

use serde::Serialize;

/// The posterior in force, as announced by the twin on `twin/posterior` (its safetensors
/// header) and confirmed by `twin/status`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PosteriorInfo {
    /// Version from the spec (or `twin/status` when no announcement was seen).
    pub version: u64,
    /// Ensemble size K (posterior samples).
    pub k: u64,
    /// Element type of the file (`F32`, `F64`), empty when unknown.
    pub dtype: String,
    /// Target variables predicted.
    pub targets: Vec<String>,
    /// The spec's free-form `provenance`, untouched (`null` when unknown).
    pub provenance: serde_json::Value,
    /// Where on the axis it was first seen serving [s of plant time].
    pub since_x: f64,
    /// Wall-clock time it was first seen serving [ms since the Unix epoch].
    pub since_unix_ms: u64,
    /// Who signed it and who checked: the dashboard for an announcement it verified, the
    /// twin's word for what only `twin/status` told; empty when unknown.
    pub signature: String,
}

/// Why announced posterior bytes could not be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("posterior announcement: {0}")]
pub struct PosteriorHeaderError(pub String);

/// Read the parts of a safetensors posterior the page shows (version, K, dtype, targets,
/// provenance) from its header alone, without loading the weights.
pub fn read_posterior_header(bytes: &[u8]) -> Result<PosteriorInfo, PosteriorHeaderError> {
    let err = |m: String| PosteriorHeaderError(m);
    let len_bytes: [u8; 8] = bytes
        .get(..8)
        .and_then(|b| b.try_into().ok())
        .ok_or_else(|| {
            err(format!(
                "{} bytes, shorter than the 8-byte header length",
                bytes.len()
            ))
        })?;
    let n = u64::from_le_bytes(len_bytes);
    let header = usize::try_from(n)
        .ok()
        .and_then(|n| bytes.get(8..8usize.checked_add(n)?))
        .ok_or_else(|| {
            err(format!(
                "header length {n} exceeds the {} bytes received",
                bytes.len()
            ))
        })?;
    let header: serde_json::Value =
        serde_json::from_slice(header).map_err(|e| err(format!("header is not JSON: {e}")))?;
    let obj = header
        .as_object()
        .ok_or_else(|| err("header is not a JSON object".into()))?;
    let spec_text = obj
        .get("__metadata__")
        .and_then(|m| m.get("spec"))
        .and_then(|s| s.as_str())
        .ok_or_else(|| err("__metadata__.spec missing".into()))?;
    let spec: serde_json::Value = serde_json::from_str(spec_text)
        .map_err(|e| err(format!("__metadata__.spec is not JSON: {e}")))?;
    let version = spec
        .get("version")
        .and_then(|v| v.as_u64())
        .ok_or_else(|| err("spec.version missing or not a positive integer".into()))?;
    let targets = spec
        .get("networks")
        .and_then(|n| n.as_array())
        .map(|nets| {
            nets.iter()
                .filter_map(|n| n.get("target").and_then(|t| t.as_str()).map(String::from))
                .collect()
        })
        .unwrap_or_default();
    // Every tensor's first dimension is K (CONTRACTS.md); take the first tensor's.
    let (k, dtype) = obj
        .iter()
        .filter(|(name, _)| name.as_str() != "__metadata__")
        .find_map(|(_, t)| {
            let k = t.get("shape")?.as_array()?.first()?.as_u64()?;
            let dtype = t.get("dtype")?.as_str()?.to_string();
            Some((k, dtype))
        })
        .ok_or_else(|| err("no tensor with a shape in the header".into()))?;
    Ok(PosteriorInfo {
        version,
        k,
        dtype,
        targets,
        provenance: spec
            .get("provenance")
            .cloned()
            .unwrap_or(serde_json::Value::Null),
        since_x: 0.0,
        since_unix_ms: 0,
        signature: String::new(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn posterior_header_is_read_and_bad_bytes_named() {
        let spec =
            r#"{"version":7,"networks":[{"target":"well1.q_l_lpm"}],"provenance":{"seed":3}}"#;
        let header = serde_json::json!({
            "__metadata__": {"format": "gaslift-twin-posterior", "spec": spec},
            "well1.q_l.b2": {"dtype": "F32", "shape": [50], "data_offsets": [0, 200]},
        })
        .to_string();
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(header.as_bytes());
        bytes.extend(std::iter::repeat_n(0u8, 200));
        let info = read_posterior_header(&bytes).unwrap();
        assert_eq!((info.version, info.k, info.dtype.as_str()), (7, 50, "F32"));
        assert_eq!(info.targets, ["well1.q_l_lpm"]);
        assert_eq!(info.provenance["seed"], 3);

        let e = read_posterior_header(b"abc").unwrap_err().to_string();
        assert!(e.contains("shorter"), "{e}");
        let mut huge = u64::MAX.to_le_bytes().to_vec();
        huge.extend_from_slice(b"{}");
        let e = read_posterior_header(&huge).unwrap_err().to_string();
        assert!(e.contains("exceeds"), "{e}");
        let mut nospec = 2u64.to_le_bytes().to_vec();
        nospec.extend_from_slice(b"{}");
        let e = read_posterior_header(&nospec).unwrap_err().to_string();
        assert!(e.contains("__metadata__.spec"), "{e}");
    }
}
