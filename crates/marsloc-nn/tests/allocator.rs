//! glibc takes both of `keep_freed_memory`'s settings (`mallopt` refuses a
//! value out of its range, such as an mmap threshold above 32 MiB). Its own
//! binary without the test harness, so the call comes first in `main`,
//! before any other thread exists, as its contract asks.

fn main() {
    // SAFETY: first thing in `main`; this binary starts no threads.
    let took = unsafe { marsloc_nn::allocator::keep_freed_memory() };
    let expected = cfg!(all(target_os = "linux", target_env = "gnu"));
    assert_eq!(
        took, expected,
        "keep_freed_memory: the allocator took its settings: {took}, expected {expected}"
    );
    // The allocator still serves a tensor-sized buffer, and gives it back.
    let buffer = vec![1.0f32; 5 << 20];
    assert_eq!(buffer.iter().sum::<f32>(), (5 << 20) as f32);
    println!("test allocator ... ok ({took})");
}
