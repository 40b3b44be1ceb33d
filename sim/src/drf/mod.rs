//! The Driver's Risk Field (in progress).
