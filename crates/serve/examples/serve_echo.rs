//! Runs the policy server with the deterministic echo backend.
//!
//! `cargo run --release -p serve --example serve_echo -- [PORT] [API_KEY]`

use std::sync::Arc;

use serve::{EchoBackend, ServerConfig};

fn main() {
    let mut args = std::env::args().skip(1);
    let port = args
        .next()
        .map(|p| p.parse::<u16>().expect("PORT must be a number"))
        .unwrap_or(8000);
    let cfg = ServerConfig {
        host: "127.0.0.1".into(),
        port,
        api_key: args.next(),
        ..ServerConfig::default()
    };
    let backend = Arc::new(EchoBackend::new(10, 7, 8));
    if let Err(e) = serve::run(cfg, backend) {
        eprintln!("serve_echo: {e}");
        std::process::exit(1);
    }
}
