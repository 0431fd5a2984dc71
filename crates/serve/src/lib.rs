//! The openpi-compatible policy server. Arrives with issue 7.
