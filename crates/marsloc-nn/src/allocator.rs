//! How the process's memory allocator treats a training step's tensors.
//!
//! A training step allocates and frees hundreds of activation and gradient
//! tensors of up to tens of megabytes. With glibc's defaults most of them
//! are mapped fresh from the kernel and unmapped again when freed, so every
//! step pays the page faults (and the kernel's zeroing) of its whole working
//! set again, on whichever thread touches the pages first: 4-5 % of a step
//! in `perf`, and in paired runs of `marsloc train` about a tenth of its
//! pairs per second. [`keep_freed_memory`] has the allocator keep freed
//! memory for the next step instead; the peak it holds is the peak the step
//! needs anyway.
//!
//! Why not a different allocator (mimalloc): in the same paired runs it
//! gained as much, but more than doubled `marsloc demo`'s peak memory
//! (31 to 75 MB), which the onboard resource figures report.

/// Largest allocation served from the allocator's heaps rather than mapped
/// on its own: glibc's ceiling for the setting, above every tensor of the
/// thesis network at batch 32 (its largest, 20 MB, is alpha 1.0's first
/// expanded map).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const MMAP_THRESHOLD: i32 = 32 << 20;

/// Free memory the heaps keep before returning any to the kernel.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const TRIM_THRESHOLD: i32 = 1 << 30;

/// Has glibc's allocator serve tensors from its heaps and keep what is
/// freed (up to [`TRIM_THRESHOLD`]) for reuse; does nothing with other C
/// libraries, whose allocators are left as they are. Returns whether both
/// settings took.
///
/// # Safety
/// Call it before the process starts any other thread (first thing in
/// `main`): glibc's `mallopt` changes settings that other threads' calls
/// read without a lock.
pub unsafe fn keep_freed_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: `mallopt` takes two integers and changes only the
        // allocator's settings; the caller guarantees that no other thread
        // exists yet to read them concurrently.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    false
}
