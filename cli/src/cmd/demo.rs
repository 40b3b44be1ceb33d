//! `drfsearch demo`.
