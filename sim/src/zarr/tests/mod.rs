//! Tests of the reader and writer against the real Lyft sample and against broken datasets.

mod bad_input;
mod round_trip;
mod sample;
mod fuzz_props;
