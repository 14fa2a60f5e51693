//! The HTTP side of hub downloads: the few endpoints huggingface_hub calls, with its
//! environment (`HF_ENDPOINT`, `HF_TOKEN`, the token file) and its error codes.
//!
//! Redirects are followed here, not by ureq: a `HEAD` of `/resolve/` stops at the
//! redirect that carries the file's metadata (`X-Linked-Etag`, as the hub's redirect
//! of an LFS file to its CDN does), and a `GET` follows at most `MAX_REDIRECTS`
//! hops, sending the token only to the endpoint's own origin (scheme, host, port):
//! a CDN never sees it.

use std::time::Duration;

use crate::error::{Error, Result};

pub const DEFAULT_ENDPOINT: &str = "https://huggingface.co";
const MAX_REDIRECTS: usize = 10;
/// Bytes of an error response's body kept for the message.
const ERROR_BODY_LIMIT: u64 = 64 * 1024;
/// Bytes of a model-info response accepted (a listing of tens of thousands of files).
const INFO_BODY_LIMIT: u64 = 64 * 1024 * 1024;

/// `HF_ENDPOINT` without a trailing slash, else the public hub.
pub fn endpoint_from_env() -> String {
    std::env::var("HF_ENDPOINT")
        .ok()
        .map(|s| s.trim().trim_end_matches('/').to_string())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| DEFAULT_ENDPOINT.to_string())
}

/// The token huggingface_hub would send: `HF_TOKEN`, else the file `HF_TOKEN_PATH`,
/// else `HF_HOME/token` (default `~/.cache/huggingface/token`). Empty, or no file
/// there, means none; a file that cannot be a token (over 4 KiB, not UTF-8, a FIFO,
/// device or directory) is an error naming it, as huggingface_hub fails on one it
/// cannot read, rather than a run going on silently without the token.
pub fn token_from_env() -> Result<Option<String>> {
    if let Ok(t) = std::env::var("HF_TOKEN") {
        let t = t.trim();
        if !t.is_empty() {
            return Ok(Some(t.to_string()));
        }
    }
    let path = match std::env::var_os("HF_TOKEN_PATH").filter(|p| !p.is_empty()) {
        Some(p) => std::path::PathBuf::from(p),
        None => match std::env::var_os("HF_HOME").filter(|p| !p.is_empty()) {
            Some(h) => std::path::PathBuf::from(h).join("token"),
            None => std::env::var_os("HOME")
                .map(std::path::PathBuf::from)
                .unwrap_or_default()
                .join(".cache/huggingface/token"),
        },
    };
    // A token is a few dozen bytes: read at most a ref's cap.
    let text = match crate::io::file::read_text_capped(&path, crate::io::file::REF_CAP) {
        Ok(text) => text,
        Err(Error::NotFound { .. }) => return Ok(None),
        Err(e) => return Err(e),
    };
    let t = text.trim();
    Ok((!t.is_empty()).then(|| t.to_string()))
}

/// `HF_HUB_OFFLINE` as huggingface_hub reads it: `1`, `true`, `yes`, `on` (any case).
pub fn offline_from_env() -> bool {
    std::env::var("HF_HUB_OFFLINE").is_ok_and(|v| {
        matches!(
            v.trim().to_ascii_lowercase().as_str(),
            "1" | "true" | "yes" | "on"
        )
    })
}

/// Percent-encodes everything but RFC 3986 unreserved characters (and `/` when
/// `keep_slash`), as huggingface_hub's `quote`.
pub fn quote(s: &str, keep_slash: bool) -> String {
    let mut out = String::with_capacity(s.len());
    for b in s.bytes() {
        if b.is_ascii_alphanumeric() || b"-._~".contains(&b) || (keep_slash && b == b'/') {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}

/// `scheme://host[:port]` of an absolute URL.
fn origin(url: &str) -> Option<&str> {
    let rest_at = url.find("://")? + 3;
    let end = url[rest_at..]
        .find(['/', '?', '#'])
        .map_or(url.len(), |i| rest_at + i);
    Some(&url[..end])
}

/// The target of a `Location` header relative to `base`.
fn join_location(base: &str, location: &str) -> Option<String> {
    if location.starts_with("http://") || location.starts_with("https://") {
        return Some(location.to_string());
    }
    let origin = origin(base)?;
    if let Some(rest) = location.strip_prefix("//") {
        let scheme = &origin[..origin.find("://")?];
        return Some(format!("{scheme}://{rest}"));
    }
    if location.starts_with('/') {
        return Some(format!("{origin}{location}"));
    }
    let path = &base[origin.len()..];
    let path = &path[..path.find(['?', '#']).unwrap_or(path.len())];
    let dir = &path[..path.rfind('/').map_or(0, |i| i + 1)];
    let dir = if dir.is_empty() { "/" } else { dir };
    Some(format!("{origin}{dir}{location}"))
}

/// One HTTP response: status, the headers gse reads, the body still unread.
pub struct Reply {
    pub url: String,
    pub status: u16,
    headers: ureq::http::HeaderMap,
    pub body: ureq::Body,
}

impl Reply {
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers.get(name).and_then(|v| v.to_str().ok())
    }
    /// An ETag-like header without its quotes and weak marker.
    pub fn etag(&self, name: &str) -> Option<String> {
        let v = self.header(name)?.trim();
        let v = v.strip_prefix("W/").unwrap_or(v);
        let v = v.trim_matches('"');
        (!v.is_empty()).then(|| v.to_string())
    }
    pub fn number(&self, name: &str) -> Option<u64> {
        self.header(name)?.trim().parse().ok()
    }
    fn is_redirect(&self) -> bool {
        matches!(self.status, 301 | 302 | 303 | 307 | 308)
    }
}

/// A client of one hub endpoint.
pub struct Client {
    agent: ureq::Agent,
    pub endpoint: String,
    token: Option<String>,
}

/// What a request is for, so that a failure says it in the user's terms.
pub struct Target<'a> {
    pub id: &'a str,
    pub revision: &'a str,
    pub file: Option<&'a str>,
}

impl Client {
    /// A client of `HF_ENDPOINT` with the token of [`token_from_env`] (an error when
    /// a token file is there but cannot be read as one).
    pub fn from_env() -> Result<Self> {
        Ok(Self::new(endpoint_from_env(), token_from_env()?))
    }

    pub fn new(endpoint: String, token: Option<String>) -> Self {
        let agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .max_redirects(0)
            .timeout_connect(Some(Duration::from_secs(30)))
            .timeout_recv_response(Some(Duration::from_secs(120)))
            // A stalled body fails the read (and is resumed), instead of hanging.
            .timeout_per_read(Some(Duration::from_secs(60)))
            .user_agent(format!("gse/{}", env!("CARGO_PKG_VERSION")))
            .build()
            .new_agent();
        Client {
            agent,
            endpoint,
            token,
        }
    }

    pub fn has_token(&self) -> bool {
        self.token.is_some()
    }

    fn send(&self, method: &str, url: &str, range_from: u64) -> Result<Reply> {
        let same_origin = origin(url).is_some() && origin(url) == origin(&self.endpoint);
        let mut req = match method {
            "HEAD" => self.agent.head(url),
            _ => self.agent.get(url),
        };
        if let (true, Some(t)) = (same_origin, &self.token) {
            req = req.header("Authorization", format!("Bearer {t}"));
        }
        if range_from > 0 {
            req = req.header("Range", format!("bytes={range_from}-"));
        }
        let resp = req.call().map_err(|e| self.unreachable(url, &e))?;
        let (parts, body) = resp.into_parts();
        Ok(Reply {
            url: url.to_string(),
            status: parts.status.as_u16(),
            headers: parts.headers,
            body,
        })
    }

    fn unreachable(&self, url: &str, e: &ureq::Error) -> Error {
        Error::HubUnreachable {
            endpoint: self.endpoint.clone(),
            url: url.to_string(),
            reason: e.to_string(),
        }
    }

    /// `GET {endpoint}/api/models/{id}/revision/{revision}?blobs=true`: the commit the
    /// revision names and the files of that commit.
    pub fn model_info(&self, id: &str, revision: &str) -> Result<serde_json::Value> {
        let url = format!(
            "{}/api/models/{id}/revision/{}?blobs=true",
            self.endpoint,
            quote(revision, false)
        );
        let mut reply = self.follow("GET", &url, 0)?;
        let target = Target {
            id,
            revision,
            file: None,
        };
        self.check(&mut reply, &target)?;
        let text = reply
            .body
            .with_config()
            .limit(INFO_BODY_LIMIT)
            .read_to_string()
            .map_err(|e| self.unreachable(&url, &e))?;
        serde_json::from_str(&text).map_err(|e| Error::HubBadResponse {
            url: url.clone(),
            reason: format!("the model info is not JSON: {e}"),
        })
    }

    /// `HEAD {endpoint}/{id}/resolve/{commit}/{file}`: the response that carries the
    /// file's metadata (the first one with an `X-Linked-Etag`, or the final one).
    pub fn head_file(&self, target: &Target) -> Result<Reply> {
        let file = target.file.unwrap_or_default();
        let mut url = format!(
            "{}/{}/resolve/{}/{}",
            self.endpoint,
            target.id,
            quote(target.revision, false),
            quote(file, true)
        );
        for _ in 0..=MAX_REDIRECTS {
            let mut reply = self.send("HEAD", &url, 0)?;
            if reply.is_redirect() && reply.header("x-linked-etag").is_none() {
                url = self.location(&reply)?;
                continue;
            }
            if !reply.is_redirect() {
                self.check(&mut reply, target)?;
            }
            return Ok(reply);
        }
        Err(self.too_many_redirects(&url))
    }

    /// `GET url` from byte `range_from` on, redirects followed; the status is checked.
    pub fn get_file(&self, url: &str, range_from: u64, target: &Target) -> Result<Reply> {
        let mut reply = self.follow("GET", url, range_from)?;
        if reply.status != 416 {
            self.check(&mut reply, target)?;
        }
        Ok(reply)
    }

    fn follow(&self, method: &str, url: &str, range_from: u64) -> Result<Reply> {
        let mut url = url.to_string();
        for _ in 0..=MAX_REDIRECTS {
            let reply = self.send(method, &url, range_from)?;
            if !reply.is_redirect() {
                return Ok(reply);
            }
            url = self.location(&reply)?;
        }
        Err(self.too_many_redirects(&url))
    }

    fn location(&self, reply: &Reply) -> Result<String> {
        reply
            .header("location")
            .and_then(|l| join_location(&reply.url, l))
            .ok_or_else(|| Error::HubBadResponse {
                url: reply.url.clone(),
                reason: format!("a {} redirect without a usable Location", reply.status),
            })
    }

    fn too_many_redirects(&self, url: &str) -> Error {
        Error::HubBadResponse {
            url: url.to_string(),
            reason: format!("more than {MAX_REDIRECTS} redirects"),
        }
    }

    /// Maps a failed status to the error huggingface_hub would raise
    /// (`X-Error-Code`: `RepoNotFound`, `GatedRepo`, `RevisionNotFound`,
    /// `EntryNotFound`), else a plain status error.
    pub fn check(&self, reply: &mut Reply, t: &Target) -> Result<()> {
        if (200..300).contains(&reply.status) {
            return Ok(());
        }
        let code = reply.header("x-error-code").unwrap_or_default().to_string();
        let mut message = reply
            .header("x-error-message")
            .unwrap_or_default()
            .to_string();
        if message.is_empty() {
            let body = reply
                .body
                .with_config()
                .limit(ERROR_BODY_LIMIT)
                .read_to_string()
                .unwrap_or_default();
            message = serde_json::from_str::<serde_json::Value>(&body)
                .ok()
                .and_then(|v| v.get("error").and_then(|e| e.as_str()).map(str::to_string))
                .unwrap_or_else(|| body.chars().take(200).collect());
        }
        let (id, revision) = (t.id.to_string(), t.revision.to_string());
        let status = reply.status;
        Err(
            if code == "RepoNotFound" || (status == 404 && code.is_empty() && t.file.is_none()) {
                Error::HubRepoNotFound {
                    id,
                    endpoint: self.endpoint.clone(),
                }
            } else if code == "GatedRepo" || status == 401 || status == 403 {
                Error::HubGated {
                    id,
                    status,
                    has_token: self.has_token(),
                    message,
                }
            } else if code == "RevisionNotFound" {
                Error::HubRevisionNotFound { id, revision }
            } else if code == "EntryNotFound" || (status == 404 && t.file.is_some()) {
                Error::HubEntryNotFound {
                    id,
                    revision,
                    file: t.file.unwrap_or_default().to_string(),
                }
            } else {
                Error::HubStatus {
                    url: reply.url.clone(),
                    status,
                    message,
                }
            },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn locations_join_like_a_browser() {
        let base = "http://127.0.0.1:9/Org/M/resolve/abc/sub/f.bin?x=1";
        assert_eq!(origin(base), Some("http://127.0.0.1:9"));
        assert_eq!(
            join_location(base, "/cdn/1").as_deref(),
            Some("http://127.0.0.1:9/cdn/1")
        );
        assert_eq!(
            join_location(base, "g.bin").as_deref(),
            Some("http://127.0.0.1:9/Org/M/resolve/abc/sub/g.bin")
        );
        assert_eq!(
            join_location(base, "https://cdn.example/x").as_deref(),
            Some("https://cdn.example/x")
        );
        assert_eq!(
            join_location(base, "//cdn.example/x").as_deref(),
            Some("http://cdn.example/x")
        );
        assert_eq!(origin("https://h.example"), Some("https://h.example"));
        assert_ne!(
            origin("http://127.0.0.1:9/a"),
            origin("http://127.0.0.1:10/a")
        );
    }

    #[test]
    fn quoting_matches_huggingface_hub() {
        assert_eq!(quote("refs/pr/1", false), "refs%2Fpr%2F1");
        assert_eq!(
            quote("1_Pooling/config.json", true),
            "1_Pooling/config.json"
        );
        assert_eq!(quote("a b+c", true), "a%20b%2Bc");
    }
}
