//! Cognitive tracker, cognitive node and drift-source identification (being written).
