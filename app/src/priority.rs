//! The display comes first: threads that render for an in-process server run at a lower
//! scheduling priority, so they take what the display leaves and cannot starve it.

/// The niceness render threads get where the idle class is refused: CFS then gives a nice-0
/// display thread ~30× their share.
pub const RENDER_NICE: i32 = 15;

/// Lowers the calling thread to the idle scheduling class (Linux: per thread): it runs only
/// on a core no other thread wants, and a waking display thread preempts it at once, where a
/// niced thread would finish its slice first. Niceness `RENDER_NICE` as well, where the idle
/// class is refused.
pub fn lower_this_thread() {
    set_this_thread(RENDER_NICE, true);
}

/// Display-side work that is not due at this vsync (decoding arrived frames): below the
/// display's own threads, above rendering.
pub fn below_display() {
    set_this_thread(DECODE_NICE, false);
}

/// The niceness of the client's network and decode threads: the lowest of the normal class,
/// so a waking display thread preempts them at once, and still above the idle-class renderers.
pub const DECODE_NICE: i32 = 19;

fn set_this_thread(nice: i32, idle: bool) {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: gettid, sched_setscheduler and setpriority take plain integers and a pointer
        // to a local `sched_param`; with a thread id they change that thread alone. Lowering
        // needs no privilege; a failure (a seccomp filter) leaves the priority as it was.
        unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::pid_t;
            if idle {
                let param = libc::sched_param { sched_priority: 0 };
                if libc::sched_setscheduler(tid, libc::SCHED_IDLE, &param) != 0 {
                    tracing::debug!("sched_setscheduler: {}", std::io::Error::last_os_error());
                }
            }
            if libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, nice) != 0 {
                tracing::debug!("setpriority: {}", std::io::Error::last_os_error());
            }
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

/// A tokio runtime for the display's clients: its threads (network, decode) below the display.
pub fn client_runtime() -> std::io::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .thread_name("client")
        .on_thread_start(below_display)
        .enable_all()
        .build()
}

/// A tokio runtime for in-process servers, its threads at render priority when `low`.
pub fn server_runtime(low: bool) -> std::io::Result<tokio::runtime::Runtime> {
    let mut b = tokio::runtime::Builder::new_multi_thread();
    b.worker_threads(1).thread_name("server").enable_all();
    if low {
        b.on_thread_start(lower_this_thread);
    }
    b.build()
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
        // SAFETY: sched_getscheduler(0) asks about the calling thread.
        let class = std::thread::spawn(|| {
            super::lower_this_thread();
            unsafe { libc::sched_getscheduler(0) }
        })
        .join()
        .unwrap();
        assert_eq!(class, libc::SCHED_IDLE);
        assert_ne!(unsafe { libc::sched_getscheduler(0) }, libc::SCHED_IDLE);
        assert_ne!(me, Some(super::RENDER_NICE));
        assert_eq!(super::this_thread_nice(), me);
    }
}
