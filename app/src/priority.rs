//! The display comes first: threads that render for an in-process server run at a lower
//! scheduling priority, so they take what the display leaves and cannot starve it.

/// The niceness render threads get: CFS then gives a nice-0 display thread ~30× their share.
pub const RENDER_NICE: i32 = 15;

/// Lowers the calling thread's priority to `RENDER_NICE` (Linux: per thread).
pub fn lower_this_thread() {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: gettid and setpriority take and return plain integers; on Linux
        // PRIO_PROCESS with a thread id changes that thread alone. A failure (no permission
        // to lower, which cannot happen, or a seccomp filter) leaves the priority as it was.
        let r = unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            libc::setpriority(libc::PRIO_PROCESS, tid, RENDER_NICE)
        };
        if r != 0 {
            tracing::debug!("setpriority: {}", std::io::Error::last_os_error());
        }
    }
}

/// The current thread's niceness (Linux), for tests.
#[cfg(test)]
pub fn this_thread_nice() -> Option<i32> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: as above; getpriority returns the niceness (errno tells errors apart, and
        // niceness values are never confused with -1 here: render threads are at 15).
        let n = unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            libc::getpriority(libc::PRIO_PROCESS, tid)
        };
        Some(n)
    }
    #[cfg(not(target_os = "linux"))]
    None
}

/// The global rayon pool (where servers render) at render priority. Call before any use of it.
pub fn lower_global_render_pool() {
    let threads = std::thread::available_parallelism().map_or(2, |n| n.get());
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("render-{i}"))
        .start_handler(|_| lower_this_thread())
        .build_global();
}

/// A tokio runtime for in-process servers, its threads at render priority.
pub fn server_runtime() -> std::io::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name("server")
        .on_thread_start(lower_this_thread)
        .enable_all()
        .build()
}

#[cfg(test)]
mod tests {
    #[test]
    fn render_threads_run_below_the_display() {
        let me = super::this_thread_nice();
        let render = std::thread::spawn(|| {
            super::lower_this_thread();
            super::this_thread_nice()
        })
        .join()
        .unwrap();
        // Only the render thread was lowered; this (display) thread kept its priority.
        assert_eq!(render, Some(super::RENDER_NICE));
        assert_ne!(me, Some(super::RENDER_NICE));
        assert_eq!(super::this_thread_nice(), me);
    }
}
