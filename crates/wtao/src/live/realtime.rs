//! What a real-time thread asks of Linux: a CPU of its own, memory that is never paged out, and
//! the FIFO scheduler. Each step that the machine refuses (no privilege, a container) is a
//! warning for the caller to print once, never an error.

/// Priority asked for under SCHED_FIFO (1–99; high, below the kernel's own threads at 99).
pub const FIFO_PRIORITY: i32 = 80;

/// Pins the calling thread to `cpu`. Errors (a CPU this process may not use) name `--cpu`.
pub fn pin(cpu: usize) -> crate::Result<()> {
    let available = std::thread::available_parallelism().map_or(1, |n| n.get());
    // SAFETY: cpu_set_t is plain data; the CPU_* helpers only touch the set.
    let ok = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_ZERO(&mut set);
        if cpu >= libc::CPU_SETSIZE as usize {
            false
        } else {
            libc::CPU_SET(cpu, &mut set);
            libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0
        }
    };
    if ok {
        Ok(())
    } else {
        Err(crate::Error::invalid(
            "--cpu",
            cpu,
            format!(
                "must be a CPU this process may run on ({available} available here): {}",
                std::io::Error::last_os_error()
            ),
        ))
    }
}

/// Locks the process's memory (current and future) in RAM; the refusal, if any, in words.
pub fn lock_memory() -> Result<(), String> {
    // SAFETY: mlockall takes flags only.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 {
        Ok(())
    } else {
        Err(format!(
            "memory not locked (mlockall: {}); pages may be swapped out",
            std::io::Error::last_os_error()
        ))
    }
}

/// Whether the kernel throttles real-time threads (`/proc/sys/kernel/sched_rt_runtime_us` is
/// not −1): a SCHED_FIFO thread that never sleeps is then stopped for the rest of each period
/// (50 ms of every second by default), so a spinning loop must not run under it.
pub fn rt_throttled() -> bool {
    std::fs::read_to_string("/proc/sys/kernel/sched_rt_runtime_us")
        .map_or(true, |s| s.trim() != "-1")
}

/// Puts the calling thread under SCHED_FIFO at [`FIFO_PRIORITY`]; the refusal, if any, in words.
pub fn fifo() -> Result<(), String> {
    let param = libc::sched_param {
        sched_priority: FIFO_PRIORITY,
    };
    // SAFETY: sets the calling thread's policy; param is a valid sched_param.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0 {
        Ok(())
    } else {
        Err(format!(
            "SCHED_FIFO not granted ({}); the loop runs under the normal scheduler",
            std::io::Error::last_os_error()
        ))
    }
}
