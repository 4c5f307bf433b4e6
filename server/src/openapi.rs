//! The API's contract: the OpenAPI 3.1 document, built from the handlers' own
//! annotations and types as `api::router` registers them (so a route cannot be served
//! without being documented), and the pieces every operation shares: the bearer schemes
//! and the error answers any route can give.

use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::openapi::{ContentBuilder, OpenApi, Ref, ResponseBuilder};

/// The document's fixed parts; `api::router` adds the paths.
#[derive(utoipa::OpenApi)]
#[openapi(
    info(
        title = "Tessera",
        description = "A render farm for ray-traced HDR images: upload a CENG795 scene, follow its tiles, \
download EXR and PNG. Job routes take a client token, operator routes the admin token, worker routes the \
worker token (registration) or the worker's own secret. Every refusal is `{\"error\": {\"code\", \"message\", \
\"details\"}}`."
    ),
    tags(
        (name = "jobs", description = "Submitting, following, cancelling and downloading jobs"),
        (name = "operations", description = "Health, workers, metrics and this document"),
        (name = "workers", description = "The protocol between the server and `tessera-worker`"),
    ),
    components(schemas(tessera_proto::rest::ErrorBody)),
    modifiers(&Shared)
)]
pub struct ApiDoc;

/// Security schemes, and the error answers shared by every operation.
struct Shared;

impl utoipa::Modify for Shared {
    fn modify(&self, doc: &mut OpenApi) {
        let comps = doc.components.get_or_insert_with(Default::default);
        for (name, what) in [
            ("client", "A client token (`--token`); the admin token also works"),
            ("admin", "The admin token (`--admin-token`)"),
            ("metrics", "A metrics token (`--metrics-token`): /metrics only"),
            ("worker_token", "The worker token (`--worker-token`), at registration"),
            ("worker_secret", "The secret a worker was given at registration"),
        ] {
            let scheme = HttpBuilder::new().scheme(HttpAuthScheme::Bearer).description(Some(what)).build();
            comps.add_security_scheme(name, SecurityScheme::Http(scheme));
        }
    }
}

fn error_response(description: &str) -> utoipa::openapi::Response {
    ResponseBuilder::new()
        .description(description)
        .content("application/json", ContentBuilder::new().schema(Some(Ref::from_schema_name("ErrorBody"))).build())
        .build()
}

/// Adds the answers any operation can give (a foreign origin, a malformed request, a
/// stalled body, a missing token, an internal error) where its annotation does not
/// already say more. Done once over the finished document, so that the handlers'
/// annotations list only what is particular to them.
pub fn add_shared_errors(doc: &mut OpenApi) {
    for item in doc.paths.paths.values_mut() {
        for op in
            [&mut item.get, &mut item.put, &mut item.post, &mut item.patch, &mut item.delete].into_iter().flatten()
        {
            let secured = op.security.as_ref().is_some_and(|s| !s.is_empty());
            let has_body = op.request_body.is_some();
            let mut add = |code: &str, what: &str| {
                op.responses.responses.entry(code.to_string()).or_insert_with(|| error_response(what).into());
            };
            add("400", "The request is malformed (a path segment, a query parameter or the body)");
            add("403", "The request came from a page of another origin, or named a host that is not this server");
            add("500", "The server failed; the message says what");
            if secured {
                add("401", "No token, or not one this route takes");
            }
            if has_body {
                add("408", "The body did not arrive in time (--body-timeout-secs)");
                add("413", "The body is larger than this route takes");
                add("415", "The body is not of the content type this route takes");
                add("422", "The body is well-formed but not what this route takes");
            }
        }
    }
}
