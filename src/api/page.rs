//! The web page at `/`: plain HTML, CSS and JavaScript compiled into the binary (no build step,
//! nothing loaded from elsewhere), served with a Content-Security-Policy that allows only this
//! server. The page calls the same API as any client, with the key typed into it.

use axum::http::{header, HeaderName, HeaderValue};
use axum::response::{IntoResponse, Response};

const INDEX_HTML: &str = include_str!("ui/index.html");
const APP_JS: &str = include_str!("ui/app.js");
const RENDER_JS: &str = include_str!("ui/render.js");
const APP_CSS: &str = include_str!("ui/app.css");

/// Paths of the page's own files; served without an API key (they hold no data).
pub const PATHS: &[&str] = &["/", "/ui/app.js", "/ui/render.js", "/ui/app.css"];

/// Scripts and styles from this server only, no inline code, no plugins, no framing; images
/// also from `blob:` (files fetched with the key) and `data:`.
pub const CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self'; \
    img-src 'self' blob: data:; connect-src 'self'; form-action 'none'; base-uri 'none'; \
    frame-ancestors 'none'";

fn asset(body: &'static str, media_type: &'static str) -> Response {
    let mut resp = body.into_response();
    let h = resp.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(media_type));
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(CSP),
    );
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(
        HeaderName::from_static("referrer-policy"),
        HeaderValue::from_static("no-referrer"),
    );
    // The page changes with the binary; a stale copy would call an API it does not match.
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    resp
}

pub(super) async fn index() -> Response {
    asset(INDEX_HTML, "text/html; charset=utf-8")
}

pub(super) async fn app_js() -> Response {
    asset(APP_JS, "text/javascript; charset=utf-8")
}

pub(super) async fn render_js() -> Response {
    asset(RENDER_JS, "text/javascript; charset=utf-8")
}

pub(super) async fn app_css() -> Response {
    asset(APP_CSS, "text/css; charset=utf-8")
}
