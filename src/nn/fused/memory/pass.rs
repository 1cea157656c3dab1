//! What every memory model's passes share: which input gradient a backward pass returns ([`InputGrad`]), what
//! a forward pass keeps for it ([`Keep`]), and what a forward pass reads besides the windows
//! ([`PassOptions`]: the newest time index of each window and the dropout seed), with the dropout seed
//! streams of one update.

/// Which input gradient an encoder's backward pass returns.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InputGrad {
    None,
    /// `[n, L·in]`, the whole window.
    All,
    /// `[n, s]`: the window's last `s` columns alone, inside its newest step (the actor loss's action, which
    /// enters there only; the GRU's recursion then stops after one step).
    LastStep(usize),
}

/// What an encoder's forward pass keeps for its backward pass.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Keep {
    /// Everything: parameter gradients and any input gradient.
    All,
    /// The newest step's alone: enough for [`InputGrad::LastStep`] without parameter gradients (the actor
    /// loss through F), where the GRU's recursion stops after one step. The older steps run without caches.
    NewestStep,
    /// Nothing: the output alone (target networks, z from B).
    Nothing,
}

/// What a forward pass over windows reads besides the windows: each window's newest time index (the transformer's
/// positions; `None` for flat inputs) and, for a training forward pass of a model with dropout, the seed of
/// its masks (`None`: no dropout, as Burn's forward passes off the autodiff graph).
#[derive(Clone, Copy, Debug, Default)]
pub struct PassOptions<'a> {
    pub t_last: Option<&'a [usize]>,
    pub dropout: Option<u64>,
}

impl PassOptions<'_> {
    /// No time indices and no dropout.
    pub const NONE: PassOptions<'static> = PassOptions {
        t_last: None,
        dropout: None,
    };
}

/// A seed of its own for each of one update's forward passes with dropout (`stream` numbers them).
pub fn dropout_stream(seed: u64, stream: u64) -> u64 {
    // splitmix64 of the pair: nearby seeds and streams give unrelated masks
    let mut x = seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}
