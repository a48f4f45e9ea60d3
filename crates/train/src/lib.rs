//! dftrain: datasets (`dftrain data ...`), the paper's networks in Burn and their training
//! (`dftrain fit`, paper §4).

pub mod cli;
pub mod data;
pub mod eval;
pub mod export;
pub mod fit;
pub mod model;
pub mod plot;
pub mod synth;
pub mod train;

pub use cli::run;
