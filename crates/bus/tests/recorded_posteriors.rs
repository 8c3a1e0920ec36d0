//! Issue #28: the recorder keeps every posterior announcement (a recording is the evidence),
//! and its file's metadata says which ones verified under its trusted keys and why the others
//! did not. Read back with the mcap crate's own reader.

use bus::Keys;
use bus::mcap_io::McapRecorder;
use bus::signing::{PosteriorSignature, SigningKey, TrustedKeys};

#[test]
fn every_announcement_is_recorded_with_its_signature_check() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("r.mcap");
    let (k, foreign) = (
        SigningKey::from_bytes(&[7; 32]),
        SigningKey::from_bytes(&[9; 32]),
    );
    let keys = Keys::new("rec").unwrap();
    let key = keys.twin_posterior();
    let mut rec = McapRecorder::create(&path, &keys, 1 << 20)
        .unwrap()
        .with_trusted(Some(TrustedKeys::from_keys([k.verifying_key()])));
    let bytes = b"posterior bytes".to_vec();
    let good = PosteriorSignature::sign(&bytes, &k).to_json();
    let cases: [(&[u8], Option<Vec<u8>>); 4] = [
        (&bytes, Some(good.clone())),
        (&bytes, None),
        (
            &bytes,
            Some(PosteriorSignature::sign(&bytes, &foreign).to_json()),
        ),
        (b"other bytes", Some(good)),
    ];
    for (i, (payload, sig)) in cases.iter().enumerate() {
        rec.write_attached(
            &key,
            "application/octet-stream",
            payload,
            sig.as_deref(),
            i as u64,
        )
        .unwrap();
    }
    let summary = rec.finish().unwrap();
    let verdicts: Vec<&str> = summary
        .posteriors
        .iter()
        .map(|p| p.verdict.as_str())
        .collect();
    assert!(verdicts[0].starts_with("signed by key"), "{verdicts:?}");
    for (v, why) in verdicts[1..]
        .iter()
        .zip(["unsigned", "untrusted key", "bad signature"])
    {
        assert!(v.starts_with("REFUSED") && v.contains(why), "{v}");
    }
    // All four are in the file, and the metadata lists the checks.
    let data = std::fs::read(&path).unwrap();
    let n = mcap::MessageStream::new(&data)
        .unwrap()
        .filter(|m| {
            m.as_ref()
                .unwrap()
                .channel
                .topic
                .ends_with("twin/posterior")
        })
        .count();
    assert_eq!(n, 4);
    let summary_section = mcap::Summary::read(&data).unwrap().unwrap();
    let meta = summary_section
        .metadata_indexes
        .iter()
        .find(|m| m.name == "gaslift.recorder")
        .expect("gaslift.recorder metadata");
    let record = mcap::read::metadata(&data, meta).unwrap();
    let listed: serde_json::Value = serde_json::from_str(&record.metadata["posteriors"]).unwrap();
    assert_eq!(listed.as_array().unwrap().len(), 4);
    assert!(
        listed[2]["verdict"]
            .as_str()
            .unwrap()
            .contains("untrusted key")
    );
    assert!(listed[1]["signature"].is_null() && listed[0]["signature"].is_string());
}
