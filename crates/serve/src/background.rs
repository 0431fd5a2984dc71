//! A server on its own thread and tokio runtime, for callers without a runtime of their own
//! (load benchmarks, tests driving it with the blocking [`crate::Client`]).

use std::net::SocketAddr;
use std::sync::Arc;
use std::thread::JoinHandle;

use tokio::sync::oneshot;

use crate::backend::PolicyBackend;
use crate::config::{ServeError, ServerConfig};
use crate::server::Server;

pub struct BackgroundServer {
    addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    thread: Option<JoinHandle<Result<(), ServeError>>>,
}

impl BackgroundServer {
    /// Binds `cfg.host:cfg.port` (port 0 picks a free one) and serves until [`Self::stop`]
    /// or drop.
    pub fn start(
        cfg: ServerConfig,
        backend: Arc<dyn PolicyBackend>,
    ) -> Result<BackgroundServer, ServeError> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .build()?;
        let server = rt.block_on(Server::bind(cfg, backend))?;
        let addr = server.local_addr()?;
        let (tx, rx) = oneshot::channel::<()>();
        let thread = std::thread::Builder::new()
            .name("serve-runtime".into())
            .spawn(move || {
                rt.block_on(server.serve(async {
                    let _ = rx.await;
                }))
            })?;
        Ok(BackgroundServer {
            addr,
            stop: Some(tx),
            thread: Some(thread),
        })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// `ws://HOST:PORT`
    pub fn url(&self) -> String {
        format!("ws://{}", self.addr)
    }

    /// Closes open connections and waits for the server to finish.
    pub fn stop(mut self) -> Result<(), ServeError> {
        self.shutdown()
    }

    fn shutdown(&mut self) -> Result<(), ServeError> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        match self.thread.take().map(JoinHandle::join) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(ServeError::Config("the server thread panicked".into())),
            None => Ok(()),
        }
    }
}

impl Drop for BackgroundServer {
    fn drop(&mut self) {
        let _ = self.shutdown();
    }
}
