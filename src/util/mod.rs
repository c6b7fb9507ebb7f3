//! Helpers with no domain of their own, shared by every module: [`fs`] (files that appear
//! complete or not at all, and the temporaries of killed runs), [`rng`] (the one seeded
//! random generator), [`invalid`] (the typed error of validators) and [`path_io`] (the I/O error
//! that names its path).
pub mod fs;
pub mod invalid;
pub mod path_io;
pub mod rng;
