//! deepfly-core: the contract every deepfly crate shares (paper §3.2, §4.2–4.3).
//!
//! - [`boxes`]: navigable-space boxes, their validation and left-to-right order;
//! - [`target`]: the 12-number regression target, decoding and the order-failure check;
//! - [`waypoint`]: the largest box's centre and its bearing;
//! - [`disparity`]: float disparity, its 16-bit file form and the 0–255 normalisation;
//! - [`augment`]: mirroring and Gaussian smoothing;
//! - [`dataset`]: the on-disk dataset format, its loader and checker;
//! - [`convert`]: COCO / YOLO / Pascal VOC import and export;
//! - [`config`]: TOML config files with precise errors;
//! - [`atomic`]: atomic writes;
//! - [`draw`]: maps with boxes and waypoints as pictures;
//! - [`progress`]: progress of long jobs (a bar on a terminal, plain lines otherwise);
//! - [`scratch`]: working memory kept per thread between calls;
//! - [`model`]: the exported-model contract (architecture, sidecar) between dftrain and dfinfer;
//! - [`shared`]: the workplace's shared data, for tests and benchmarks.

pub mod atomic;
pub mod augment;
pub mod boxes;
pub mod config;
pub mod convert;
pub mod dataset;
pub mod disparity;
pub mod draw;
pub mod model;
pub mod progress;
pub mod scratch;
pub mod shared;
pub mod target;
pub mod waypoint;

pub use boxes::{FrameSize, MAX_BOXES, NavBox};
pub use target::{Target, TargetConfig, TargetUnits};
