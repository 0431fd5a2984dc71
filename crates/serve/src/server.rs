//! The server: binds the configured address, starts the batcher, accepts connections (one
//! async task each, [`crate::http::handle_tcp`]) until shutdown, then closes them (code 1001);
//! [`serve`] and [`run`] are its entry points.

use crate::backend::PolicyBackend;
use crate::batcher;
use crate::config::{ServeError, ServerConfig};
use crate::http::handle_tcp;
use crate::msgpack::{self, Value};
use crate::session::Shared;
use std::future::Future;
use std::net::SocketAddr;
use std::sync::atomic::AtomicUsize;
use std::sync::Arc;
use std::time::Duration;
use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio::task::JoinSet;

/// A bound, not yet running server.
pub struct Server {
    listener: TcpListener,
    cfg: ServerConfig,
    backend: Arc<dyn PolicyBackend>,
}

impl Server {
    /// Binds `cfg.host:cfg.port`.
    pub async fn bind(
        cfg: ServerConfig,
        backend: Arc<dyn PolicyBackend>,
    ) -> Result<Server, ServeError> {
        cfg.check(backend.max_batch())?;
        let listener = TcpListener::bind((cfg.host.as_str(), cfg.port)).await?;
        Ok(Server {
            listener,
            cfg,
            backend,
        })
    }

    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.listener.local_addr()
    }

    /// Serves until `shutdown` resolves, then closes open connections (code 1001) and returns.
    pub async fn serve(self, shutdown: impl Future<Output = ()>) -> Result<(), ServeError> {
        let Server {
            listener,
            cfg,
            backend,
        } = self;
        let metadata = msgpack::encode(&Value::from_json(&backend.metadata()));
        let sessions = Arc::new(AtomicUsize::new(0));
        let max_batch = cfg.max_batch.min(backend.max_batch());
        let max_wait = Duration::from_millis(cfg.max_wait_ms);
        let tx = batcher::spawn(backend.clone(), max_batch, max_wait, sessions.clone())?;
        let shared = Arc::new(Shared {
            cfg,
            metadata,
            backend,
            jobs: tx,
            sessions,
        });
        let (stop_tx, stop_rx) = watch::channel(false);
        let mut tasks = JoinSet::new();
        tracing::info!(addr = ?listener.local_addr().ok(), "policy server listening");
        tokio::pin!(shutdown);
        loop {
            tokio::select! {
                _ = &mut shutdown => break,
                accepted = listener.accept() => match accepted {
                    Ok((tcp, peer)) => {
                        let _ = tcp.set_nodelay(true);
                        tasks.spawn(handle_tcp(tcp, peer, shared.clone(), stop_rx.clone()));
                    }
                    Err(e) => {
                        // e.g. EMFILE: back off instead of spinning.
                        tracing::warn!("accept failed: {e}");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                    }
                },
                Some(_) = tasks.join_next(), if !tasks.is_empty() => {}
            }
        }
        let _ = stop_tx.send(true);
        let drain = async { while tasks.join_next().await.is_some() {} };
        if tokio::time::timeout(Duration::from_secs(5), drain)
            .await
            .is_err()
        {
            tasks.abort_all();
        }
        Ok(())
    }
}

/// Binds and serves until `shutdown` resolves.
pub async fn serve(
    cfg: ServerConfig,
    backend: Arc<dyn PolicyBackend>,
    shutdown: impl Future<Output = ()>,
) -> Result<(), ServeError> {
    Server::bind(cfg, backend).await?.serve(shutdown).await
}

/// Blocking entry point: builds a tokio runtime and serves until Ctrl-C.
pub fn run(cfg: ServerConfig, backend: Arc<dyn PolicyBackend>) -> Result<(), ServeError> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let server = Server::bind(cfg, backend).await?;
        eprintln!("serving on ws://{}", server.local_addr()?);
        server
            .serve(async {
                let _ = tokio::signal::ctrl_c().await;
            })
            .await
    })
}
