//! Who may do what: API tokens with a `read` or `admin` scope, checked by one middleware layer
//! on every request.
//!
//! Tokens are 256 random bits from the operating system's CSPRNG. Only their SHA-256 is stored.
//! A password KDF (argon2, bcrypt) exists to slow down guessing of *low-entropy* secrets from a
//! stolen hash; a 256-bit random token cannot be guessed however fast the hash is, so one
//! SHA-256 is enough and keeps the per-request lookup cheap. A request's token is hashed and
//! looked up by that hash (an indexed equality match): no secret is compared byte by byte, and
//! nothing is cached, so `token revoke` (from any process sharing the database) takes effect on
//! the very next request.
//!
//! The policy ([`Policy`]): on loopback, tokens are off unless `--require-tokens`; on any other
//! address they are on, and `serve` refuses to start without an active admin token unless
//! `--insecure-no-auth`. With tokens on, every write (any method but GET/HEAD) needs an admin
//! token, and reads need a read or admin token unless `--public-read`. `/healthz`, the
//! OpenAPI description and the dashboard's static files (`/`, `/assets/...`: the same bytes for
//! everyone, no data) are always open; everything the dashboard shows comes from the API and is
//! checked there. There are no cookies: the dashboard sends the token in the `Authorization`
//! header, so a page of another origin cannot make a request that carries it (CSRF), and no
//! CORS header is ever sent.

use std::net::SocketAddr;

use axum::extract::{Request, State};
use axum::http::{header, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};
use sqlx::{AnyPool, Row};

use crate::error::ApiError;
use crate::job_db::{now_ms, StoreError};
use crate::state::Shared;

/// What a token allows. `Admin` includes everything `Read` allows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Scope {
    /// GET endpoints: lists, jobs, results, downloads, the event stream, metrics.
    Read,
    /// Everything: uploads, job create/cancel/retry/delete, bag and dataset changes.
    Admin,
}

impl Scope {
    pub fn as_str(self) -> &'static str {
        match self {
            Scope::Read => "read",
            Scope::Admin => "admin",
        }
    }
}

impl std::str::FromStr for Scope {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "read" => Ok(Scope::Read),
            "admin" => Ok(Scope::Admin),
            _ => Err(format!("unknown scope '{s}' (read or admin)")),
        }
    }
}

/// Whether requests need a token, resolved once at start from the listen address and flags.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Policy {
    pub tokens_required: bool,
    /// With tokens on: GET/HEAD requests are answered without a token.
    pub public_read: bool,
}

impl Policy {
    /// The policy of `serve` on `listen`: tokens are on off loopback (unless `insecure_no_auth`)
    /// and wherever `require_tokens` asks for them.
    pub fn resolve(
        listen: SocketAddr,
        require_tokens: bool,
        public_read: bool,
        insecure_no_auth: bool,
    ) -> anyhow::Result<Policy> {
        anyhow::ensure!(
            !(require_tokens && insecure_no_auth),
            "--require-tokens and --insecure-no-auth contradict each other"
        );
        let tokens_required = require_tokens || (!listen.ip().is_loopback() && !insecure_no_auth);
        Ok(Policy {
            tokens_required,
            public_read,
        })
    }

    /// The scope a request needs, or `None` when it needs no token.
    pub fn needs(&self, method: &Method, path: &str) -> Option<Scope> {
        if !self.tokens_required || always_open(path) {
            return None;
        }
        if method == Method::GET || method == Method::HEAD {
            (!self.public_read).then_some(Scope::Read)
        } else {
            Some(Scope::Admin)
        }
    }
}

/// Liveness (a load balancer's probe carries no token and learns only "ok"), the API's
/// description, and the dashboard's code, which is the same for everyone and holds no data.
fn always_open(path: &str) -> bool {
    matches!(path, "/healthz" | "/" | "/api/v1/openapi.json") || path.starts_with("/assets/")
}

/// Refuses a start in which tokens are required but no admin token exists: nobody could
/// upload or queue anything, and the fix is one command.
pub async fn check_startup(
    pool: &AnyPool,
    policy: Policy,
    listen: SocketAddr,
    data_dir: &std::path::Path,
) -> anyhow::Result<()> {
    if !policy.tokens_required {
        if !listen.ip().is_loopback() {
            tracing::warn!(%listen, "serving without authentication (--insecure-no-auth)");
            eprintln!(
                "warning: listening on {listen} without authentication (--insecure-no-auth): anyone who can reach it can upload, run and delete"
            );
        }
        return Ok(());
    }
    let admins: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM tokens WHERE scope = 'admin' AND revoked_at IS NULL",
    )
    .fetch_one(pool)
    .await?;
    anyhow::ensure!(
        admins > 0,
        "API tokens are required (listening on {listen}{}) but {} holds no active admin token.\n  \
         Create one with: lidarlabel token create --scope admin --data {}\n  \
         or, on a trusted network only, serve without authentication: --insecure-no-auth",
        if listen.ip().is_loopback() {
            " with --require-tokens"
        } else {
            ", not a loopback address"
        },
        data_dir.display(),
        data_dir.display()
    );
    Ok(())
}

/// The middleware: checks the bearer token of every request against the policy.
pub async fn layer(State(s): State<Shared>, req: Request, next: Next) -> Response {
    let Some(need) = s.auth.needs(req.method(), req.uri().path()) else {
        return next.run(req).await;
    };
    let Some(token) = bearer(&req) else {
        return unauthorized(
            "unauthorized",
            "this request needs an API token: send `Authorization: Bearer <token>` (`lidarlabel token create` makes one)",
        );
    };
    match lookup(s.store.pool(), token).await {
        Ok(Some(scope)) if scope >= need => next.run(req).await,
        Ok(Some(scope)) => ApiError::new(
            StatusCode::FORBIDDEN,
            "forbidden",
            format!(
                "this token has the {} scope; {} {} needs {}",
                scope.as_str(),
                req.method(),
                req.uri().path(),
                need.as_str()
            ),
        )
        .into_response(),
        Ok(None) => unauthorized("invalid_token", "the API token is unknown or revoked"),
        Err(e) => ApiError::internal(e).into_response(),
    }
}

fn bearer(req: &Request) -> Option<&str> {
    let v = req.headers().get(header::AUTHORIZATION)?.to_str().ok()?;
    let (scheme, token) = v.split_once(' ')?;
    scheme
        .eq_ignore_ascii_case("bearer")
        .then(|| token.trim())
        .filter(|t| !t.is_empty())
}

fn unauthorized(code: &'static str, message: &str) -> Response {
    let mut r = ApiError::new(StatusCode::UNAUTHORIZED, code, message).into_response();
    // RFC 6750. Browsers show no login prompt for Bearer (they do for Basic).
    r.headers_mut().insert(
        header::WWW_AUTHENTICATE,
        HeaderValue::from_static("Bearer realm=\"lidarlabel\""),
    );
    r
}

// ---------------------------------------------------------------- tokens in the database

/// A token as listed: never the secret, never its hash.
#[derive(Debug, Clone)]
pub struct TokenInfo {
    pub id: String,
    pub name: String,
    pub scope: Scope,
    pub created_at: i64,
    pub revoked_at: Option<i64>,
}

fn hash(token: &str) -> String {
    hex::encode(Sha256::digest(token.as_bytes()))
}

/// Creates a token; returns its row and the token, which exists nowhere else afterwards.
pub async fn create(
    pool: &AnyPool,
    scope: Scope,
    name: &str,
) -> Result<(TokenInfo, String), StoreError> {
    let mut secret = [0u8; 32];
    getrandom::fill(&mut secret)
        .map_err(|e| StoreError::Conflict(format!("the system's random source failed: {e}")))?;
    let token = format!("llt_{}", hex::encode(secret));
    let id = format!("tok_{}", &uuid::Uuid::new_v4().simple().to_string()[..12]);
    let created_at = now_ms();
    sqlx::query(
        "INSERT INTO tokens (id, name, scope, hash, created_at) VALUES ($1, $2, $3, $4, $5)",
    )
    .bind(&id)
    .bind(name)
    .bind(scope.as_str())
    .bind(hash(&token))
    .bind(created_at)
    .execute(pool)
    .await?;
    let info = TokenInfo {
        id,
        name: name.to_string(),
        scope,
        created_at,
        revoked_at: None,
    };
    Ok((info, token))
}

/// All tokens, oldest first, revoked ones included.
pub async fn list(pool: &AnyPool) -> Result<Vec<TokenInfo>, StoreError> {
    let rows = sqlx::query(
        "SELECT id, name, scope, created_at, revoked_at FROM tokens ORDER BY created_at, id",
    )
    .fetch_all(pool)
    .await?;
    Ok(rows
        .iter()
        .map(|r| TokenInfo {
            id: r.get("id"),
            name: r.get("name"),
            scope: r.get::<String, _>("scope").parse().unwrap_or(Scope::Read),
            created_at: r.get("created_at"),
            revoked_at: r.get("revoked_at"),
        })
        .collect())
}

/// Revokes a token; `Ok(false)` when it already was.
pub async fn revoke(pool: &AnyPool, id: &str) -> Result<bool, StoreError> {
    let done =
        sqlx::query("UPDATE tokens SET revoked_at = $1 WHERE id = $2 AND revoked_at IS NULL")
            .bind(now_ms())
            .bind(id)
            .execute(pool)
            .await?
            .rows_affected();
    if done == 1 {
        return Ok(true);
    }
    let exists: Option<i64> = sqlx::query_scalar("SELECT 1 FROM tokens WHERE id = $1")
        .bind(id)
        .fetch_optional(pool)
        .await?;
    match exists {
        Some(_) => Ok(false),
        None => Err(StoreError::NotFound(format!("no token {id}"))),
    }
}

/// The scope of an active token.
pub async fn lookup(pool: &AnyPool, token: &str) -> Result<Option<Scope>, StoreError> {
    let scope: Option<String> =
        sqlx::query_scalar("SELECT scope FROM tokens WHERE hash = $1 AND revoked_at IS NULL")
            .bind(hash(token))
            .fetch_optional(pool)
            .await?;
    Ok(scope.and_then(|s| s.parse().ok()))
}

/// The name of a valid token, for the record of who did what.
pub async fn token_name(pool: &AnyPool, token: &str) -> Result<Option<String>, StoreError> {
    Ok(
        sqlx::query_scalar("SELECT name FROM tokens WHERE hash = $1 AND revoked_at IS NULL")
            .bind(hash(token))
            .fetch_optional(pool)
            .await?,
    )
}

// ---------------------------------------------------------------- OpenAPI

/// Adds the bearer scheme to the description and marks every operation with what it needs:
/// `/healthz` nothing; reads a token or nothing (the policy decides); writes an admin token,
/// with the 401 and 403 they can answer.
pub fn document(api: &mut utoipa::openapi::OpenApi) {
    use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityRequirement};
    use utoipa::openapi::{RefOr, ResponseBuilder};
    let scheme = HttpBuilder::new()
        .scheme(HttpAuthScheme::Bearer)
        .bearer_format("llt_<64 hex digits>")
        .description(Some(
            "An API token from `lidarlabel token create --scope read|admin`. Scope `read`: GET \
             endpoints and the event stream; scope `admin`: everything. Needed only when the \
             server requires tokens (any non-loopback address, or --require-tokens); reads \
             then need one unless the server runs with --public-read.",
        ))
        .build();
    api.components
        .get_or_insert_with(Default::default)
        .add_security_scheme(
            "bearer",
            utoipa::openapi::security::SecurityScheme::Http(scheme),
        );
    let error = |d: &str| {
        RefOr::T(
            ResponseBuilder::new()
                .description(d)
                .content(
                    "application/json",
                    utoipa::openapi::ContentBuilder::new()
                        .schema(Some(utoipa::openapi::Ref::from_schema_name("ErrorBody")))
                        .build(),
                )
                .build(),
        )
    };
    for (path, item) in api.paths.paths.iter_mut() {
        let ops = [
            (Method::GET, &mut item.get),
            (Method::HEAD, &mut item.head),
            (Method::PUT, &mut item.put),
            (Method::POST, &mut item.post),
            (Method::DELETE, &mut item.delete),
            (Method::PATCH, &mut item.patch),
        ];
        for (method, op) in ops {
            let Some(op) = op.as_mut() else { continue };
            let strict = Policy {
                tokens_required: true,
                public_read: false,
            };
            match strict.needs(&method, path) {
                None => op.security = Some(vec![SecurityRequirement::default()]),
                Some(scope) => {
                    // `{}` too: the token is optional where the policy does not ask for one.
                    op.security = Some(vec![
                        SecurityRequirement::new("bearer", Vec::<String>::new()),
                        SecurityRequirement::default(),
                    ]);
                    let r = &mut op.responses.responses;
                    r.entry("401".into())
                        .or_insert_with(|| error("no token, or an unknown or revoked one"));
                    if scope == Scope::Admin {
                        r.entry("403".into()).or_insert_with(|| {
                            error("the token has the read scope; this needs admin")
                        });
                    }
                }
            }
        }
    }
}
