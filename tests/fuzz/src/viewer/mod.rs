//! The display's parsers, compiled from the app's own files (the app is a binary crate).

#[path = "../../../../app/src/viewer/tracker.rs"]
#[allow(dead_code)]
pub mod tracker;
#[path = "../../../../app/src/viewer/wall_file.rs"]
pub mod wall_file;
