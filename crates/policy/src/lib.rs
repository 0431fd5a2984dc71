//! The DualCoT-VLA policy (query tokens, the two CoT streams, the DiT action head). Arrives with issue 3.
