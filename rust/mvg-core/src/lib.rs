//! mvg-core: sparse depth-hint sampling, multi-view aggregation and occlusion filtering for
//! guided multi-view stereo (Poggi, Conti, Mattoccia, IROS 2022), and the image-guided fill of
//! sparse hints into dense depth ([`bilateral_fill`]), and the hint maps of world points
//! ([`points_to_hints`]), in pure Rust.
//!
//! All buffers are plain row-major slices with explicit sizes ([`Dims`]); camera matrices are
//! f64 (`intrinsics` 3x3 with pixel centres at integer coordinates, `cam_from_world` 4x4
//! world-to-camera). A depth that is finite and `> 0` is a hint; anything else is "no hint".
//! Every function validates its input and returns a [`HintError`] instead of panicking.

// `!(x > 0.0)` is used on purpose throughout: unlike `x <= 0.0` it is also true for NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod aggregate;
mod bits;
pub mod camera;
pub mod dims;
pub mod error;
pub mod fill;
pub mod filter;
pub(crate) mod map;
pub mod points;
pub mod rng;
pub mod sample;
pub mod standalone;

pub use aggregate::{aggregate_hints, AggregateParams, CameraSlices, Mode, Output};
pub use dims::{Dims, Exec};
pub use error::HintError;
pub use fill::{bilateral_fill, FillInput, FillParams};
pub use filter::{FilterParams, SurfaceParams};
pub use points::points_to_hints;
pub use rng::derive_seed;
pub use sample::{sample_hints, Pattern, SampleParams};
pub use standalone::{filter_hints, MapInput};
