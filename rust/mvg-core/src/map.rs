//! The aggregated reference map of one sample: depth per pixel plus, for each pixel, which
//! hint put it there (a reference hint, or a projected hit with its source view and the
//! sub-pixel offset lost by rounding).

/// Tag of a pixel with no hint.
pub const NONE: u32 = u32::MAX;
/// Tag of a pixel holding a hint of the reference view itself.
pub const REF: u32 = u32::MAX - 1;

/// A hint projected from a source view into the reference view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Row-major index of the reference pixel it landed on.
    pub target: u32,
    /// Depth in the reference camera.
    pub z: f32,
    /// Sub-pixel offset `projected - rounded` in x (columns) and y (rows), each in `[-0.5, 0.5]`.
    pub dx: f32,
    pub dy: f32,
    /// Index of the view that measured it (>= 1).
    pub view: u16,
}

/// One sample's aggregated map. `depth[p] > 0` exactly where `tags[p] != NONE`; `hits` may
/// hold hits that lost their pixel to a nearer one (their tag points elsewhere).
pub struct HintMap<'a> {
    pub height: usize,
    pub width: usize,
    pub depth: &'a mut [f32],
    /// `NONE`, `REF`, or an index into `hits`.
    pub tags: Vec<u32>,
    pub hits: Vec<Hit>,
}

impl HintMap<'_> {
    /// Source view of pixel `p`: -1 none, 0 reference, `v` a source view.
    pub fn source(&self, p: usize) -> i32 {
        match self.tags[p] {
            NONE => -1,
            REF => 0,
            i => i32::from(self.hits[i as usize].view),
        }
    }

    /// Sub-pixel position `(x, y)` of the hint at pixel `p` (the pixel centre for reference hints).
    #[inline]
    pub fn position(&self, p: usize) -> (f64, f64) {
        let (u, v) = ((p % self.width) as f64, (p / self.width) as f64);
        match self.tags[p] {
            NONE | REF => (u, v),
            i => {
                let h = &self.hits[i as usize];
                (u + f64::from(h.dx), v + f64::from(h.dy))
            }
        }
    }

    /// The projected hints that hold their pixel, in the order they were recorded.
    pub fn winners(&self) -> impl Iterator<Item = &Hit> + '_ {
        self.hits
            .iter()
            .enumerate()
            .filter(|(i, h)| self.tags[h.target as usize] == *i as u32)
            .map(|(_, h)| h)
    }

    /// Removes the hints at the given pixels.
    pub fn remove(&mut self, pixels: &[u32]) {
        for &p in pixels {
            self.depth[p as usize] = 0.0;
            self.tags[p as usize] = NONE;
        }
    }

    /// Writes the source map (`-1` none, `0` reference, `v` source view).
    pub fn write_sources(&self, out: &mut [i32]) {
        for (o, &t) in out.iter_mut().zip(&self.tags) {
            *o = match t {
                NONE => -1,
                REF => 0,
                i => i32::from(self.hits[i as usize].view),
            };
        }
    }
}
