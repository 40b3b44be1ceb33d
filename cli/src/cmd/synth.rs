//! `drfsearch synth`: a seeded synthetic dataset in the Lyft format.
