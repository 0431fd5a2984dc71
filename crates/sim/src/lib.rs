//! The embedded tabletop benchmark. Arrives with issue 5.
