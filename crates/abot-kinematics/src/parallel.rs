//! Batch execution over rayon's pool, and what to do after a `fork`.
//!
//! Work is split into fixed chunks so that results never depend on the number of threads.
//! Small batches stay on the caller's thread: spreading them costs more than it saves.

use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};

static ENABLED: AtomicBool = AtomicBool::new(true);
static POOL_USED: AtomicBool = AtomicBool::new(false);

/// Items handed to one rayon task.
const CHUNK: usize = 2048;

/// Switches batch parallelism on or off for the whole process.
pub fn set_parallelism(enabled: bool) {
    ENABLED.store(enabled, Ordering::SeqCst);
}

/// Whether batch functions may use rayon's pool.
#[must_use]
pub fn parallelism() -> bool {
    ENABLED.load(Ordering::SeqCst)
}

/// Records that rayon's pool has been started (by this crate or a caller using the same switch),
/// so that [`after_fork_in_child`] knows the child must not wait on it.
pub fn note_pool_used() {
    POOL_USED.store(true, Ordering::SeqCst);
}

/// Call in a forked child. If the parent had started rayon's pool, its threads do not exist in
/// the child and waiting on them would hang forever, so the child runs everything on its own
/// thread from then on (torch DataLoader workers are such children).
pub fn after_fork_in_child() {
    if POOL_USED.load(Ordering::SeqCst) {
        ENABLED.store(false, Ordering::SeqCst);
    }
}

/// Fills `n` output items of `width` values each by calling `f(item_index, out_item)`.
///
/// On failure returns the smallest failing item index with its error, whatever the thread
/// schedule, so the "first bad index" in an error message is deterministic.
pub(crate) fn map_items<E, F>(n: usize, width: usize, f: F) -> Result<Vec<f64>, (usize, E)>
where
    E: Send,
    F: Fn(usize, &mut [f64]) -> Result<(), E> + Sync,
{
    map_chunked(n, width, CHUNK, f)
}

/// [`map_items`] with `chunk` items per rayon task (costlier items want smaller chunks); runs
/// on the caller's thread below two chunks.
pub fn map_chunked<E, F>(n: usize, width: usize, chunk: usize, f: F) -> Result<Vec<f64>, (usize, E)>
where
    E: Send,
    F: Fn(usize, &mut [f64]) -> Result<(), E> + Sync,
{
    let chunk = chunk.max(1);
    // `vec!` of zeros is a calloc: large buffers come from the OS already zeroed, no memset.
    let mut out = vec![0.0; n * width];
    if width == 0 || n == 0 {
        return Ok(out);
    }
    let run = |first: usize, chunk: &mut [f64]| -> Result<(), (usize, E)> {
        for (k, item) in chunk.chunks_exact_mut(width).enumerate() {
            f(first + k, item).map_err(|e| (first + k, e))?;
        }
        Ok(())
    };
    if n >= 2 * chunk && parallelism() {
        note_pool_used();
        out.par_chunks_mut(chunk * width)
            .enumerate()
            .map(|(c, part)| run(c * chunk, part))
            .reduce(
                || Ok(()),
                |a, b| match (a, b) {
                    (Err(x), Err(y)) => Err(if x.0 <= y.0 { x } else { y }),
                    (Err(x), Ok(())) | (Ok(()), Err(x)) => Err(x),
                    (Ok(()), Ok(())) => Ok(()),
                },
            )?;
    } else {
        run(0, &mut out)?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_error_is_the_smallest_index_in_parallel() {
        let n = 10 * CHUNK;
        let bad = [3 * CHUNK + 7, 9 * CHUNK + 1, 5 * CHUNK];
        let r = map_items(n, 1, |i, o| {
            if bad.contains(&i) {
                return Err(i);
            }
            o[0] = i as f64;
            Ok(())
        });
        assert_eq!(r, Err((3 * CHUNK + 7, 3 * CHUNK + 7)));
    }

    #[test]
    fn parallel_and_sequential_agree() {
        let f = |i: usize, o: &mut [f64]| -> Result<(), ()> {
            o[0] = (i as f64).sin();
            o[1] = i as f64;
            Ok(())
        };
        let n = 7 * CHUNK + 3;
        let par = map_items(n, 2, f).unwrap();
        set_parallelism(false);
        let seq = map_items(n, 2, f).unwrap();
        set_parallelism(true);
        assert_eq!(par, seq);
    }
}
