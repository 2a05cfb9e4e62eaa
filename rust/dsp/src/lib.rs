//! hearing-touch audio frontend core, with no Python in it.
//!
//! decode -> channel mean (with mask) -> polyphase resampler carrying state -> model-rate
//! sample buffer with an absolute counter and gap accounting -> STFT -> sparse filterbank ->
//! dB or ln -> window-wide top_db clamp -> per-bin normalisation.
//!
//! One definition serves batch and streaming: the window after capture sample `n` is computed
//! from the model-rate samples whose resampler support lies entirely before `n`; for frames on
//! the absolute grid it is the last `T` complete frames. `batch` and `Stream` share every
//! arithmetic routine, so their outputs are identical.

pub mod clock;
pub mod decode;
pub mod error;
pub mod frontend;
pub mod resample;
pub mod spectrum;
pub mod warm;

pub use clock::CaptureClock;
pub use decode::{Decoding, Samples};
pub use error::{DspError, ErrorKind, Result};
pub use frontend::{batch, Stream, WindowInfo};
pub use resample::{resample_full, ResampleKernel, Resampler};
pub use spectrum::{Compression, Engine, Filterbank, MelScale, SpecConfig};
pub use warm::KeepWarm;
