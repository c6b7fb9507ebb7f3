//! Helpers with no domain of their own, shared by every module: `fs` (files that appear
//! complete or not at all, and the temporaries of killed runs), `rng` (the one seeded random
//! generator, [`SplitMix64`]), `invalid` (the typed error of validators, [`Invalid`]) and
//! `path_io` (the I/O error that names its path, [`PathIoError`]).
//!
//! The submodules are crate-private (the rest of the crate reaches in through
//! `crate::util::<submodule>` paths); the types that public signatures carry are re-exported here.
pub(crate) mod fs;
pub(crate) mod invalid;
pub(crate) mod path_io;
pub(crate) mod rng;

pub use invalid::Invalid;
pub use path_io::PathIoError;
pub use rng::SplitMix64;
