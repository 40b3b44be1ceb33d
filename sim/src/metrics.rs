//! l5kit closed-loop metrics (in progress).
