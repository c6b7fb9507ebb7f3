//! Helpers with no domain of their own, shared by every module: [`fs`] (files that appear
//! complete or not at all, and the temporaries of killed runs), [`rng`] (the one seeded
//! random generator) and [`invalid`] (the typed error of validators).
pub mod fs;
pub mod invalid;
pub mod rng;
