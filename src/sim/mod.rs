//! `fram-eval`'s simulator side: the bridge protocol to the Python LIBERO workers, the worker
//! processes, the evaluation scheduler with cross-worker policy batching, results, videos and
//! demo replay.
pub mod collect;
pub mod eval;
pub mod plus;
pub(crate) mod protocol;
pub mod replay;
pub mod results;
pub mod suite;
pub mod video;
pub mod worker;
