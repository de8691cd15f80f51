//! Sizes of a batch of hint maps and the execution choice (serial or rayon).

use crate::error::HintError;

/// Sizes of a `[batch, views, height, width]` stack of maps, row-major, view 0 the reference.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dims {
    pub batch: usize,
    pub views: usize,
    pub height: usize,
    pub width: usize,
}

/// Largest number of pixels in one map: pixel indices are stored as `u32` with two reserved tags.
pub const MAX_PIXELS: usize = (u32::MAX - 2) as usize;

impl Dims {
    /// Pixels in one map (`height * width`).
    pub fn pixels(&self) -> usize {
        self.height * self.width
    }

    /// Elements of the whole `[batch, views, height, width]` stack.
    pub fn stack_len(&self) -> Result<usize, HintError> {
        self.batch
            .checked_mul(self.views)
            .and_then(|n| n.checked_mul(self.pixels()))
            .ok_or(HintError::Size {
                arg: "hints",
                problem: "the array is too large".into(),
            })
    }

    /// Refuses zero views, an empty image or one too large to index with `u32`.
    pub fn validate(&self, arg: &'static str) -> Result<(), HintError> {
        if self.views == 0 {
            return Err(HintError::Size {
                arg,
                problem: "expected at least one view (V >= 1, view 0 is the reference), got V = 0"
                    .into(),
            });
        }
        if self.height == 0 || self.width == 0 {
            return Err(HintError::Size {
                arg,
                problem: format!(
                    "expected a non-empty image, got H x W = {} x {}",
                    self.height, self.width
                ),
            });
        }
        match self.height.checked_mul(self.width) {
            Some(n) if n <= MAX_PIXELS => {}
            _ => {
                return Err(HintError::Size {
                    arg,
                    problem: format!(
                        "image of {} x {} pixels is too large (at most {MAX_PIXELS} pixels)",
                        self.height, self.width
                    ),
                })
            }
        }
        if self.views > u16::MAX as usize {
            return Err(HintError::Size {
                arg,
                problem: format!("at most {} views, got {}", u16::MAX, self.views),
            });
        }
        self.stack_len().map(|_| ())
    }
}

/// How the core runs: one thread, or rayon tasks on the current pool (the caller picks the
/// pool with `ThreadPool::install`). Results are identical either way.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Exec {
    Serial,
    Parallel,
}

/// Runs `f` on each `(index, chunk)` of `data` split in chunks of `chunk` elements, serially or
/// with rayon. The chunks are disjoint, so the result does not depend on scheduling.
pub(crate) fn for_each_chunk<T, F>(exec: Exec, data: &mut [T], chunk: usize, f: F)
where
    T: Send,
    F: Fn(usize, &mut [T]) + Sync + Send,
{
    use rayon::prelude::*;
    if chunk == 0 {
        return;
    }
    match exec {
        Exec::Serial => data
            .chunks_mut(chunk)
            .enumerate()
            .for_each(|(i, c)| f(i, c)),
        Exec::Parallel => data
            .par_chunks_mut(chunk)
            .enumerate()
            .for_each(|(i, c)| f(i, c)),
    }
}

/// Runs `f(index, a_chunk, b_chunk)` on matching chunks of `a` and of the optional `b`, serially
/// or with rayon.
pub(crate) fn for_each_pair<T, U, F>(
    exec: Exec,
    a: &mut [T],
    b: Option<&mut [U]>,
    chunk: usize,
    f: F,
) where
    T: Send,
    U: Send,
    F: Fn(usize, &mut [T], Option<&mut [U]>) + Sync + Send,
{
    for_each_pair_with(exec, a, b, chunk, || (), |_, i, x, y| f(i, x, y));
}

/// [`for_each_pair`] with a scratch value `S` per worker: `init()` makes one for the serial
/// loop, or one per rayon worker task, and `f(scratch, index, a_chunk, b_chunk)` may reuse its
/// buffers from one chunk to the next (it must not let them change a result).
pub(crate) fn for_each_pair_with<T, U, S, I, F>(
    exec: Exec,
    a: &mut [T],
    b: Option<&mut [U]>,
    chunk: usize,
    init: I,
    f: F,
) where
    T: Send,
    U: Send,
    I: Fn() -> S + Sync + Send,
    F: Fn(&mut S, usize, &mut [T], Option<&mut [U]>) + Sync + Send,
{
    use rayon::prelude::*;
    if chunk == 0 {
        return;
    }
    let count = a.len() / chunk;
    let mut b_chunks: Vec<Option<&mut [U]>> = match b {
        Some(b) => b.chunks_mut(chunk).map(Some).collect(),
        None => (0..count).map(|_| None).collect(),
    };
    b_chunks.resize_with(count, || None);
    type Job<'x, T, U> = (usize, (&'x mut [T], Option<&'x mut [U]>));
    let jobs: Vec<Job<'_, T, U>> = a.chunks_mut(chunk).zip(b_chunks).enumerate().collect();
    match exec {
        Exec::Serial => {
            let mut scratch = init();
            jobs.into_iter()
                .for_each(|(i, (x, y))| f(&mut scratch, i, x, y))
        }
        Exec::Parallel => jobs
            .into_par_iter()
            .for_each_init(init, |scratch, (i, (x, y))| f(scratch, i, x, y)),
    }
}
