//! The page's static files, embedded in the binary: the dashboard's own sources from `web/src`
//! and the chart library (uPlot, pinned in web/package-lock.json) from `web/dist`, which
//! `npm ci && npm run build` in web/ writes and which is checked in, so that building the
//! workspace needs no npm. CI runs `npm run check` there to prove web/dist matches the pin.

const FILES: &[(&str, &str, &str)] = &[
    (
        "index.html",
        "text/html; charset=utf-8",
        include_str!("../../web/src/index.html"),
    ),
    (
        "dash.js",
        "text/javascript; charset=utf-8",
        include_str!("../../web/src/dash.js"),
    ),
    (
        "dash.css",
        "text/css; charset=utf-8",
        include_str!("../../web/src/dash.css"),
    ),
    (
        "vendor/uPlot.iife.min.js",
        "text/javascript; charset=utf-8",
        include_str!("../../web/dist/uPlot.iife.min.js"),
    ),
    (
        "vendor/uPlot.min.css",
        "text/css; charset=utf-8",
        include_str!("../../web/dist/uPlot.min.css"),
    ),
];

/// The MIME type and body of an embedded file, by its path under `/`.
pub fn get(path: &str) -> Option<(&'static str, &'static str)> {
    FILES
        .iter()
        .find(|(p, _, _)| *p == path)
        .map(|(_, mime, body)| (*mime, *body))
}

/// Every embedded path.
pub fn paths() -> impl Iterator<Item = &'static str> {
    FILES.iter().map(|(p, _, _)| *p)
}

#[cfg(test)]
mod tests {
    #[test]
    fn every_file_is_embedded_and_non_empty() {
        for p in super::paths() {
            let (mime, body) = super::get(p).unwrap();
            assert!(!body.is_empty(), "{p} is empty");
            assert!(mime.starts_with("text/"), "{p}: {mime}");
        }
        assert!(
            super::get("vendor/uPlot.iife.min.js")
                .unwrap()
                .1
                .contains("uPlot")
        );
        assert!(super::get("../Cargo.toml").is_none());
    }
}
