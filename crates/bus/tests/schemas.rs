//! The checked-in `schemas/*.json` are exactly the schemas generated from the types.
//! Regenerate with `UPDATE_SCHEMAS=1 cargo test -p bus --test schemas`.

use std::path::PathBuf;

fn schema_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../schemas")
}

#[test]
fn checked_in_schemas_match_the_types() {
    let dir = schema_dir();
    let update = std::env::var_os("UPDATE_SCHEMAS").is_some();
    if update {
        std::fs::create_dir_all(&dir).unwrap();
    }
    let mut stale = Vec::new();
    let entries = bus::schema::all();
    for e in &entries {
        let path = dir.join(format!("{}.json", e.name));
        if update {
            std::fs::write(&path, &e.text).unwrap();
            continue;
        }
        match std::fs::read_to_string(&path) {
            Ok(text) if text == e.text => {}
            Ok(_) => stale.push(format!("{} differs from the type", path.display())),
            Err(err) => stale.push(format!("{}: {err}", path.display())),
        }
    }
    // No orphan files: every schema on disk belongs to a type.
    for f in std::fs::read_dir(&dir).unwrap() {
        let name = f.unwrap().file_name().to_string_lossy().into_owned();
        let known = entries.iter().any(|e| format!("{}.json", e.name) == name);
        if name.ends_with(".json") && !known {
            stale.push(format!("{name} has no type"));
        }
    }
    assert!(
        stale.is_empty(),
        "schemas out of date (run UPDATE_SCHEMAS=1 cargo test -p bus --test schemas): {stale:#?}"
    );
}
