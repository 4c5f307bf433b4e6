//! The worker's HTTP side: the servers it may call (a failed call moves along
//! `--server`'s list), the token its calls carry, and what an answer means to a worker
//! (`CallError`), on top of the client crate.

use anyhow::anyhow;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use tessera_client::{self as client, Api};

/// The servers this worker may call, and the token its calls carry.
#[derive(Clone)]
pub(crate) struct Client {
    /// The servers, in the order given; `current` is the one calls go to, shared by every
    /// clone (the comms thread and registration move on together).
    pub(crate) servers: Arc<[Api]>,
    pub(crate) current: Arc<AtomicUsize>,
    /// Sent as `Authorization: Bearer …`: the worker token to register, then the
    /// worker's own secret.
    pub(crate) bearer: Option<String>,
}

#[derive(Debug)]
pub(crate) enum CallError {
    /// The server no longer knows this worker (it restarted): register again.
    Unregistered,
    /// The server refused this call for good (a 4xx other than 401: the lease moved on,
    /// the job ended or was deleted, the result was bad); retrying would not change its mind.
    Refused {
        status: u16,
        message: String,
    },
    /// SIGTERM or SIGINT: the worker finished its tile, signed off and stops.
    Stopped,
    Other(anyhow::Error),
}

impl From<ureq::Error> for CallError {
    /// In the words the command line uses too (a certificate no root vouches for names
    /// --ca-file, a refused connection asks whether the server runs).
    fn from(e: ureq::Error) -> Self {
        CallError::Other(anyhow::anyhow!(tessera_client::transport_words(&e)))
    }
}

impl From<std::io::Error> for CallError {
    fn from(e: std::io::Error) -> Self {
        CallError::Other(e.into())
    }
}

pub(crate) type HttpResult = Result<tessera_client::Response, ureq::Error>;

/// A successful answer, or what its failure means to a worker: 401 that the server no
/// longer knows it, another 4xx the server's final word, the rest worth retrying.
pub(crate) fn answer(r: HttpResult) -> Result<tessera_client::Response, CallError> {
    tessera_client::answer(r).map_err(|e| match e {
        client::CallError::Status { status: 401, .. } => CallError::Unregistered,
        // 409: the lease moved on or the job ended; 422: a bad result; 404: the job was
        // deleted.
        client::CallError::Status { status: status @ 400..=499, message } => CallError::Refused { status, message },
        e @ client::CallError::Status { .. } => CallError::Other(anyhow!("the server {e}")),
        client::CallError::Transport(e) => CallError::Other(e.into()),
    })
}

pub(crate) fn json<T: serde::de::DeserializeOwned>(r: HttpResult) -> Result<T, CallError> {
    Ok(answer(r)?.body_mut().read_json::<T>()?)
}

impl Client {
    pub(crate) fn server(&self) -> &Api {
        &self.servers[self.current.load(Ordering::Relaxed) % self.servers.len()]
    }

    pub(crate) fn base(&self) -> &str {
        self.server().base()
    }

    /// The call failed to reach the server or found it unable to serve: the next calls
    /// go to the next server of the list (with one server, to the same).
    pub(crate) fn fail_over(&self) {
        if self.servers.len() > 1 {
            let next = (self.current.fetch_add(1, Ordering::Relaxed) + 1) % self.servers.len();
            tracing::info!(server = %self.servers[next].base(), "trying the next server");
        }
    }

    pub(crate) fn api(&self) -> Api {
        self.server().with_bearer(self.bearer.clone())
    }

    pub(crate) fn get(&self, path: &str) -> ureq::RequestBuilder<ureq::typestate::WithoutBody> {
        self.api().get(path)
    }

    pub(crate) fn post(&self, path: &str) -> ureq::RequestBuilder<ureq::typestate::WithBody> {
        self.api().post(path)
    }

    pub(crate) fn delete(&self, path: &str) -> ureq::RequestBuilder<ureq::typestate::WithoutBody> {
        self.api().delete(path)
    }
}
