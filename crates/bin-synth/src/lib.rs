//! bin-synth (work in progress).
