//! Shared problem generators for the Criterion benches.
