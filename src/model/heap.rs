//! The process heap for CPU tensor work: keep freed tensor buffers for reuse.
//!
//! This module owns [`keep_freed_memory`], which the binaries and the model benchmark call once
//! at start-up. Candle gives every tensor a fresh `Vec`, and glibc serves the large ones (above
//! its dynamic mmap threshold, at most 32 MiB) with `mmap` and returns them with `munmap` when
//! they are dropped. A training step makes and drops gigabytes of such buffers (a batch-8 224 px
//! stem activation alone is 51 MB), so nearly every tensor write starts with a page fault per
//! 4 KiB page plus a TLB shoot-down on the way back. On the 2-core machine of the README's
//! performance table that was 16 % of the paper-preset training step (perf), and keeping the
//! memory in the heap made the step 14 % faster (three interleaved runs each, off and on:
//! 2.29–2.44 s → 2.00–2.05 s) for 6 % more peak memory (1.59 → 1.69 GB).
//!
//! With glibc on Linux, [`keep_freed_memory`] sets `M_MMAP_MAX = 0` (every block from the
//! heap, reused after a `free`) and `M_TRIM_THRESHOLD` to the largest value `mallopt` takes
//! (the heap is not shrunk after every large free). The process's peak memory is then kept
//! until it exits, which is what a training or inference process wants. It does nothing when the
//! user has set any of glibc's `MALLOC_*_` tunables (their choice wins), and elsewhere.

/// Whether [`keep_freed_memory`] changed the heap's settings (false: another platform, or the
/// user set glibc `MALLOC_*_` tunables).
pub fn keep_freed_memory() -> bool {
    imp::keep_freed_memory()
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
mod imp {
    /// The glibc tunables whose presence in the environment means "leave the heap alone".
    pub(super) const USER_TUNABLES: [&str; 4] = [
        "MALLOC_MMAP_MAX_",
        "MALLOC_MMAP_THRESHOLD_",
        "MALLOC_TRIM_THRESHOLD_",
        "MALLOC_TOP_PAD_",
    ];

    pub fn keep_freed_memory() -> bool {
        if USER_TUNABLES.iter().any(|k| std::env::var_os(k).is_some())
            || std::env::var_os("GLIBC_TUNABLES").is_some()
        {
            return false;
        }
        // SAFETY: mallopt only changes glibc's allocator parameters; it is thread-safe and has
        // no memory-safety preconditions.
        unsafe {
            libc::mallopt(libc::M_MMAP_MAX, 0) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, libc::c_int::MAX) == 1
        }
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
mod imp {
    pub fn keep_freed_memory() -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[test]
    fn large_blocks_come_from_the_heap_after_keep_freed_memory() {
        // A 40 MiB block is above glibc's largest mmap threshold (32 MiB): by default it is an
        // mmap of its own, afterwards a piece of a heap (a test thread's arena holds up to
        // 64 MiB). `mallinfo2().hblkhd` counts mmapped bytes, and no thread can add to it once
        // mmap is off.
        let user_set = super::imp::USER_TUNABLES
            .iter()
            .chain(&["GLIBC_TUNABLES"])
            .any(|k| std::env::var_os(k).is_some());
        if user_set {
            assert!(!super::keep_freed_memory());
            return;
        }
        assert!(super::keep_freed_memory());
        let mmapped = || unsafe { libc::mallinfo2() }.hblkhd;
        let before = mmapped();
        let v = vec![1u8; 40 << 20];
        let during = mmapped();
        assert!(
            during <= before,
            "a 40 MiB block was mmapped: {before} → {during} bytes"
        );
        assert_eq!(v.iter().map(|&b| b as usize).sum::<usize>(), 40 << 20);
    }
}
