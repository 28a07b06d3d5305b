//! A robot link's thread above its own process's team side. `--realtime-priority P` puts
//! every thread of a service under SCHED_FIFO at P; among equal FIFO priorities none
//! preempts another, so a Zenoh thread busy with a slow reader's backlog could hold a core
//! while the link's tick waits behind it. The link's thread (an agent's control loop, the
//! simulator's stepping) runs at P + [`LINK_PRIORITY_BOOST`] instead, as libfranka puts its
//! control thread above the rest of the program.

/// How far above the process's SCHED_FIFO priority a robot link's thread runs.
pub const LINK_PRIORITY_BOOST: i32 = 10;

/// Raises the calling thread to its SCHED_FIFO priority + [`LINK_PRIORITY_BOOST`] (at most
/// the policy's maximum, 99) when it runs under SCHED_FIFO; the new priority, or `None` for
/// an ordinary thread, which is left as it is. Threads it starts afterwards inherit it.
pub fn raise_link_thread() -> std::io::Result<Option<i32>> {
    // SAFETY: sched_getscheduler(2) on the calling thread (pid 0); no pointer.
    let policy = unsafe { libc::sched_getscheduler(0) };
    if policy == -1 {
        return Err(std::io::Error::last_os_error());
    }
    if policy != libc::SCHED_FIFO {
        return Ok(None);
    }
    let mut param = libc::sched_param { sched_priority: 0 };
    // SAFETY: sched_getparam(2) writes one initialised sched_param we own.
    if unsafe { libc::sched_getparam(0, &mut param) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    // SAFETY: no arguments but the policy.
    let max = unsafe { libc::sched_get_priority_max(libc::SCHED_FIFO) };
    let raised = (param.sched_priority + LINK_PRIORITY_BOOST).min(max);
    set_fifo(raised)?;
    Ok(Some(raised))
}

/// Puts the calling thread under SCHED_FIFO at `priority`.
fn set_fifo(priority: i32) -> std::io::Result<()> {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: sched_setscheduler(2) on the calling thread with a valid sched_param.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}

/// [`raise_link_thread`] for the thread named `thread`, said in the log; a refusal (an
/// RLIMIT_RTPRIO below the raised priority) leaves it at its process's priority, warned.
pub fn raise_link_thread_logged(thread: &str) {
    match raise_link_thread() {
        Ok(Some(priority)) => tracing::info!(thread, priority, "robot link above the team side"),
        Ok(None) => {}
        Err(e) => tracing::warn!(thread, "robot link left at the process's priority: {e}"),
    }
}

/// The SCHED_FIFO priority a robot side's link thread (the simulator's stepping, which
/// stands in for the arm's own controller) asks for in an ordinary process: below
/// franka-rs's control loop, which takes the highest (99) wherever it may, as libfranka's
/// does. At an ordinary priority the stepping thread waits behind its clients' team
/// sides: when a control thread at 99 answers, the kernel's fair scheduler hands the core
/// to whichever Zenoh or tokio thread is due before the simulator.
pub const ROBOT_SIDE_PRIORITY: u8 = 80;

/// A robot side's link thread: in a SCHED_FIFO process, [`raise_link_thread`]; in an
/// ordinary one, SCHED_FIFO at `ordinary` (0: left ordinary). The priority it runs at,
/// `None` when ordinary; an error when the kernel refused (no CAP_SYS_NICE, an
/// RLIMIT_RTPRIO below it), the thread then unchanged.
pub fn raise_robot_side_thread(ordinary: u8) -> std::io::Result<Option<i32>> {
    if let Some(priority) = raise_link_thread()? {
        return Ok(Some(priority));
    }
    if ordinary == 0 {
        return Ok(None);
    }
    set_fifo(i32::from(ordinary))?;
    Ok(Some(i32::from(ordinary)))
}

/// [`raise_robot_side_thread`] for the thread named `thread`, said in the log; refused, it
/// stays ordinary, warned with what that costs.
pub fn raise_robot_side_thread_logged(thread: &str, ordinary: u8) {
    match raise_robot_side_thread(ordinary) {
        Ok(Some(priority)) => tracing::info!(thread, priority, "robot side under SCHED_FIFO"),
        Ok(None) => tracing::info!(thread, "robot side at an ordinary priority"),
        Err(e) => tracing::warn!(
            thread,
            "robot side left at an ordinary priority ({e}): its ticks wait behind the team \
             side's threads, so lock-step runs slower and real time repeats more torques"
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An ordinary thread is left ordinary; a SCHED_FIFO one (where this process may set
    /// it: root, CAP_SYS_NICE) goes up by the boost, and the threads it starts inherit it.
    #[test]
    fn a_link_thread_runs_above_its_process() {
        let ordinary = std::thread::spawn(raise_link_thread)
            .join()
            .expect("thread");
        assert_eq!(ordinary.expect("an ordinary thread"), None);
        let fifo = std::thread::spawn(|| {
            let param = libc::sched_param { sched_priority: 5 };
            // SAFETY: as above, the calling thread only.
            if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
                return None; // Not allowed here: nothing to check.
            }
            let raised = raise_link_thread().expect("raised");
            let inherited = std::thread::spawn(|| {
                let mut p = libc::sched_param { sched_priority: 0 };
                // SAFETY: as above.
                unsafe { libc::sched_getparam(0, &mut p) };
                p.sched_priority
            })
            .join()
            .expect("child");
            Some((raised, inherited))
        })
        .join()
        .expect("thread");
        if let Some((raised, inherited)) = fifo {
            assert_eq!(raised, Some(5 + LINK_PRIORITY_BOOST));
            assert_eq!(inherited, 5 + LINK_PRIORITY_BOOST);
        }
    }

    /// A robot side's thread: left ordinary when asked to, under SCHED_FIFO at the asked
    /// priority where this process may set it, refused with the kernel's reason where not
    /// (the thread then unchanged); in a SCHED_FIFO process, boosted as any link thread.
    #[test]
    fn a_robot_side_thread_asks_for_its_priority() {
        let policy = || {
            // SAFETY: as above, the calling thread only.
            let p = unsafe { libc::sched_getscheduler(0) };
            let mut param = libc::sched_param { sched_priority: 0 };
            // SAFETY: as above.
            unsafe { libc::sched_getparam(0, &mut param) };
            (p, param.sched_priority)
        };
        let left = std::thread::spawn(move || (raise_robot_side_thread(0), policy()))
            .join()
            .expect("thread");
        assert_eq!(left.0.expect("ordinary"), None);
        assert_eq!(left.1, (libc::SCHED_OTHER, 0));
        let asked = std::thread::spawn(move || (raise_robot_side_thread(12), policy()))
            .join()
            .expect("thread");
        match asked.0 {
            Ok(p) => {
                assert_eq!(p, Some(12));
                assert_eq!(asked.1, (libc::SCHED_FIFO, 12));
            }
            Err(e) => {
                assert_eq!(e.raw_os_error(), Some(libc::EPERM), "{e}");
                assert_eq!(asked.1, (libc::SCHED_OTHER, 0));
            }
        }
        let boosted = std::thread::spawn(move || {
            let param = libc::sched_param { sched_priority: 5 };
            // SAFETY: as above, the calling thread only.
            if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
                return None;
            }
            Some(raise_robot_side_thread(12).expect("raised"))
        })
        .join()
        .expect("thread");
        if let Some(p) = boosted {
            assert_eq!(p, Some(5 + LINK_PRIORITY_BOOST));
        }
    }
}
