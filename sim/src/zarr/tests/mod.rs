//! Tests of the reader and writer against the real Lyft sample and against broken datasets.

mod bad_input;
mod fuzz_props;
mod round_trip;
mod sample;
