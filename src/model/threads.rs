//! The CPU thread count of tensor work, fixed once at start-up.
//!
//! This module owns [`fix_thread_count`], which the binaries and the model benchmark call first
//! thing in `main`. candle 0.11 looks its thread count up on every CPU matmul
//! (`candle_core::utils::get_num_threads`): `RAYON_NUM_THREADS` when it is set, otherwise the
//! number of physical cores, which on a Linux machine without a preferred-core list (the 2-core
//! VM of the README's performance table) it counts by reading and parsing `/proc/cpuinfo`, on
//! every matmul. `strace` counted 296 opens of `/proc/cpuinfo` for one encode and three flow
//! steps, `perf` put the reads at 7 % of a paper-preset flow step, and the step took 21.7 /
//! 21.3 / 17.3 ms without the variable against 17.6 / 16.9 / 12.8 ms with it (three interleaved
//! pairs).
//!
//! [`fix_thread_count`] sets `RAYON_NUM_THREADS` to candle's own choice when the user has not
//! set it, so that the lookup is an environment read. Candle's gemms run on rayon's global pool,
//! which reads the same variable when it starts: it then has that many threads, which is also
//! the pool candle's own `init_global_threadpool` builds. A value the user set is left alone.

/// The variable candle and rayon read.
const VAR: &str = "RAYON_NUM_THREADS";

/// Sets `RAYON_NUM_THREADS` to candle's default thread count when it is not set; returns the
/// value now in effect, or `None` when the user's value is not a positive number (candle and
/// rayon then each fall back to their own default, as without this call).
///
/// Call it before any other thread exists (first thing in `main`): changing the environment
/// while another thread reads it is a data race in the C library.
pub fn fix_thread_count() -> Option<usize> {
    let current = std::env::var(VAR).ok();
    match setting(current.as_deref(), candle_core::utils::get_num_threads) {
        Setting::Keep(n) => n,
        Setting::Set(n) => {
            std::env::set_var(VAR, n.to_string());
            Some(n)
        }
    }
}

/// What [`fix_thread_count`] does with the variable's current value.
#[derive(Debug, PartialEq, Eq)]
enum Setting {
    /// Leave the user's value (parsed, when it is a positive number).
    Keep(Option<usize>),
    /// Set it to this count.
    Set(usize),
}

fn setting(current: Option<&str>, default: impl FnOnce() -> usize) -> Setting {
    match current {
        Some(v) => Setting::Keep(v.trim().parse().ok().filter(|&n: &usize| n > 0)),
        None => Setting::Set(default().max(1)),
    }
}

#[cfg(test)]
mod tests {
    use super::{setting, Setting};

    #[test]
    fn only_an_unset_variable_is_set() {
        assert_eq!(setting(None, || 6), Setting::Set(6));
        assert_eq!(setting(None, || 0), Setting::Set(1));
        assert_eq!(setting(Some("3"), || 6), Setting::Keep(Some(3)));
        assert_eq!(setting(Some(" 4 "), || 6), Setting::Keep(Some(4)));
        assert_eq!(setting(Some("0"), || 6), Setting::Keep(None));
        assert_eq!(setting(Some("many"), || 6), Setting::Keep(None));
        assert_eq!(setting(Some(""), || 6), Setting::Keep(None));
    }
}
