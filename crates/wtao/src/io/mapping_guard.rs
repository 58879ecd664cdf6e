//! Surviving a stream file cut short by another process (issue 24, class 5).
//!
//! A stream is a shared mapping of a file; if another process truncates the file, touching the
//! pages past its new end raises `SIGBUS`, which kills the process (no summary, telemetry not
//! flushed, socket left). Every stream mapping is registered here ([`register`]); the first
//! registration installs a `SIGBUS` handler that, for a fault inside a registered mapping,
//! replaces the mapping from the faulting page to its end with private zero pages
//! (`mmap(MAP_FIXED | MAP_ANONYMOUS)`) and marks it [`faulted`]. The faulting access is then
//! retried on the zero pages and the process goes on; its owner sees the mark and stops using the
//! stream. A fault outside every registered mapping restores the previous action, so it is
//! handled as it would have been without wtao.

use std::sync::Once;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// Mappings guarded at once (a process maps a few streams; more are simply not guarded).
const SLOTS: usize = 64;

struct Slot {
    start: AtomicUsize,
    len: AtomicUsize,
    faulted: AtomicBool,
}

#[allow(clippy::declare_interior_mutable_const)] // the initialiser of each array element
const FREE: Slot = Slot {
    start: AtomicUsize::new(0),
    len: AtomicUsize::new(0),
    faulted: AtomicBool::new(false),
};
static TABLE: [Slot; SLOTS] = [FREE; SLOTS];
static PAGE: AtomicUsize = AtomicUsize::new(4096);
static INSTALL: Once = Once::new();
/// The action `SIGBUS` had before ours, restored for a fault that is not in a stream.
static mut PREVIOUS: Option<libc::sigaction> = None;

extern "C" fn on_sigbus(_: libc::c_int, info: *mut libc::siginfo_t, _: *mut libc::c_void) {
    // SAFETY: the kernel passes a valid siginfo for SA_SIGINFO handlers.
    let addr = unsafe { (*info).si_addr() } as usize;
    let page = PAGE.load(Ordering::Relaxed);
    for slot in &TABLE {
        let (start, len) = (
            slot.start.load(Ordering::Acquire),
            slot.len.load(Ordering::Acquire),
        );
        if len == 0 || addr < start || addr >= start + len {
            continue;
        }
        let from = addr & !(page - 1);
        // SAFETY: replaces pages of a mapping this process owns (registered, not yet unmapped:
        // `unregister` runs before `munmap`) with zero pages; mmap is a plain system call.
        unsafe {
            libc::mmap(
                from as *mut libc::c_void,
                start + len - from,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_FIXED | libc::MAP_PRIVATE | libc::MAP_ANONYMOUS,
                -1,
                0,
            );
        }
        slot.faulted.store(true, Ordering::Release);
        return;
    }
    // Not a stream: the previous action handles the fault when it recurs.
    // SAFETY: PREVIOUS is written once, before the handler is installed.
    unsafe {
        let previous = std::ptr::addr_of!(PREVIOUS).read();
        match previous {
            Some(old) => libc::sigaction(libc::SIGBUS, &old, std::ptr::null_mut()),
            None => {
                libc::signal(libc::SIGBUS, libc::SIG_DFL);
                0
            }
        };
    }
}

fn install() {
    INSTALL.call_once(|| {
        // SAFETY: sysconf has no preconditions.
        let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
        if page > 0 {
            PAGE.store(page as usize, Ordering::Relaxed);
        }
        // SAFETY: sigaction structs are plain data; the handler has the SA_SIGINFO signature;
        // PREVIOUS is written here once, before the handler can run.
        unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = on_sigbus as *const () as usize;
            action.sa_flags = libc::SA_SIGINFO | libc::SA_NODEFER;
            libc::sigemptyset(&mut action.sa_mask);
            let mut old: libc::sigaction = std::mem::zeroed();
            if libc::sigaction(libc::SIGBUS, &action, &mut old) == 0 {
                std::ptr::addr_of_mut!(PREVIOUS).write(Some(old));
            }
        }
    });
}

/// Guards the mapping of `len` bytes at `start`; `None` when every slot is taken (the mapping is
/// then not guarded).
pub(crate) fn register(start: *mut u8, len: usize) -> Option<usize> {
    install();
    let k = TABLE.iter().position(|s| {
        s.start
            .compare_exchange(0, start as usize, Ordering::AcqRel, Ordering::Relaxed)
            .is_ok()
    })?;
    TABLE[k].faulted.store(false, Ordering::Release);
    TABLE[k].len.store(len, Ordering::Release);
    Some(k)
}

/// Stops guarding slot `k` (before its mapping is unmapped).
pub(crate) fn unregister(k: usize) {
    TABLE[k].len.store(0, Ordering::Release);
    TABLE[k].faulted.store(false, Ordering::Release);
    TABLE[k].start.store(0, Ordering::Release);
}

/// Whether the file of slot `k` was found cut short (its pages past the cut now read zero).
pub(crate) fn faulted(k: usize) -> bool {
    TABLE[k].faulted.load(Ordering::Acquire)
}
