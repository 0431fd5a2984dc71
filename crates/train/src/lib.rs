//! The training loop. Arrives with issue 6.
