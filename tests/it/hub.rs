//! Hub downloads against a local stand-in of the Hugging Face hub: a small HTTP/1.1
//! server on 127.0.0.1 that implements the endpoints gse calls (model info with
//! `siblings`, `HEAD`/`GET` of `/resolve/` with `X-Repo-Commit`, `ETag`,
//! `X-Linked-Etag`/`X-Linked-Size` and a redirect of LFS files to a CDN path,
//! `Range` requests, the hub's `X-Error-Code`s, a gated repository). It counts every
//! request, so "a second run makes no request at all" is asserted, and it can drop a
//! connection mid-file or corrupt a file's bytes. Every server loop is bounded in
//! requests and time; the server stops when the test drops it.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde_json::{json, Value};
use sha2::{Digest, Sha256};

use crate::common::{self, gse_cmd, run_cmd, s, synth, tmp, Run};

/// At most this many connections per listener, and this long, before a server
/// stops by itself.
const MAX_CONNECTIONS: usize = 2000;
const MAX_LIFETIME: Duration = Duration::from_secs(300);

fn sha256_hex(b: &[u8]) -> String {
    Sha256::digest(b)
        .iter()
        .map(|x| format!("{x:02x}"))
        .collect()
}

/// Files stored in LFS on the stand-in (redirected to the CDN, sha256 ETags).
fn is_lfs(name: &str) -> bool {
    name.ends_with(".safetensors") || name.ends_with(".bin") || name == "tokenizer.json"
}

/// The stand-in's ETag of a non-LFS file: 40 hex digits, git-sha1-shaped (gse only
/// names the blob after it; it is not a hash gse checks).
fn small_etag(b: &[u8]) -> String {
    sha256_hex(b)[..40].to_string()
}

#[derive(Clone)]
struct Repo {
    id: String,
    commit: String,
    /// Branches and tags, all naming `commit`.
    refs: Vec<String>,
    files: BTreeMap<String, Vec<u8>>,
    /// A gated repository's one accepted token.
    token: Option<String>,
    /// LFS redirects go to the second listener (another origin) instead of a relative
    /// path on this one.
    cdn_elsewhere: bool,
}

#[derive(Default)]
struct Faults {
    /// (file, bytes sent before the connection is dropped, how many times).
    drop: Option<(String, usize, usize)>,
    /// A file whose bytes are served with one byte flipped.
    corrupt: Option<String>,
    /// A file whose body is sent one byte per interval (a broken proxy).
    dribble: Option<(String, Duration)>,
    /// A file whose announced size is this instead of its own.
    size: Option<(String, u64)>,
}

#[derive(Clone, Debug)]
struct Req {
    cdn_listener: bool,
    method: String,
    path: String,
    range: Option<String>,
    auth: Option<String>,
}

struct State {
    repos: Vec<Repo>,
    faults: Mutex<Faults>,
    log: Mutex<Vec<Req>>,
    port: u16,
    cdn_port: u16,
}

struct Server {
    state: Arc<State>,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
}

impl Server {
    fn start(repos: Vec<Repo>) -> Server {
        let hub = TcpListener::bind("127.0.0.1:0").unwrap();
        let cdn = TcpListener::bind("127.0.0.1:0").unwrap();
        let state = Arc::new(State {
            repos,
            faults: Mutex::new(Faults::default()),
            log: Mutex::new(Vec::new()),
            port: hub.local_addr().unwrap().port(),
            cdn_port: cdn.local_addr().unwrap().port(),
        });
        let stop = Arc::new(AtomicBool::new(false));
        let threads = [(hub, false), (cdn, true)]
            .into_iter()
            .map(|(l, is_cdn)| {
                let (state, stop) = (state.clone(), stop.clone());
                std::thread::spawn(move || serve(l, is_cdn, &state, &stop))
            })
            .collect();
        Server {
            state,
            stop,
            threads,
        }
    }

    fn endpoint(&self) -> String {
        format!("http://127.0.0.1:{}", self.state.port)
    }

    fn requests(&self) -> Vec<Req> {
        self.state.log.lock().unwrap().clone()
    }

    fn clear_log(&self) {
        self.state.log.lock().unwrap().clear();
    }

    fn faults(&self) -> std::sync::MutexGuard<'_, Faults> {
        self.state.faults.lock().unwrap()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

fn serve(listener: TcpListener, is_cdn: bool, state: &State, stop: &AtomicBool) {
    listener.set_nonblocking(true).unwrap();
    let start = Instant::now();
    let mut served = 0;
    while !stop.load(Ordering::SeqCst) && served < MAX_CONNECTIONS && start.elapsed() < MAX_LIFETIME
    {
        match listener.accept() {
            Ok((stream, _)) => {
                served += 1;
                let _ = handle(stream, is_cdn, state);
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(2));
            }
            Err(_) => break,
        }
    }
}

/// One request per connection (`Connection: close`).
fn handle(stream: TcpStream, is_cdn: bool, state: &State) -> std::io::Result<()> {
    stream.set_nonblocking(false)?;
    stream.set_read_timeout(Some(Duration::from_secs(10)))?;
    stream.set_write_timeout(Some(Duration::from_secs(10)))?;
    let mut reader = BufReader::new(stream.try_clone()?);
    let mut line = String::new();
    reader.read_line(&mut line)?;
    let mut parts = line.split_whitespace();
    let (method, target) = (
        parts.next().unwrap_or_default().to_string(),
        parts.next().unwrap_or_default().to_string(),
    );
    let mut headers = BTreeMap::new();
    for _ in 0..100 {
        let mut h = String::new();
        if reader.read_line(&mut h)? == 0 || h.trim().is_empty() {
            break;
        }
        if let Some((k, v)) = h.split_once(':') {
            headers.insert(k.trim().to_ascii_lowercase(), v.trim().to_string());
        }
    }
    let path = target.split('?').next().unwrap_or_default().to_string();
    let req = Req {
        cdn_listener: is_cdn,
        method: method.clone(),
        path: path.clone(),
        range: headers.get("range").cloned(),
        auth: headers.get("authorization").cloned(),
    };
    state.log.lock().unwrap().push(req.clone());
    let mut out = stream;
    route(&req, is_cdn, state, &mut out)
}

fn decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        let hex = b
            .get(i + 1..i + 3)
            .and_then(|h| std::str::from_utf8(h).ok());
        match (b[i], hex.and_then(|h| u8::from_str_radix(h, 16).ok())) {
            (b'%', Some(v)) => {
                out.push(v);
                i += 3;
            }
            (c, _) => {
                out.push(c);
                i += 1;
            }
        }
    }
    String::from_utf8_lossy(&out).into_owned()
}

type Headers = Vec<(String, String)>;

fn respond(
    out: &mut TcpStream,
    req: &Req,
    status: &str,
    headers: &Headers,
    body: &[u8],
) -> std::io::Result<()> {
    let mut head = format!("HTTP/1.1 {status}\r\nConnection: close\r\n");
    for (k, v) in headers {
        head.push_str(&format!("{k}: {v}\r\n"));
    }
    if !headers.iter().any(|(k, _)| k == "Content-Length") {
        head.push_str(&format!("Content-Length: {}\r\n", body.len()));
    }
    head.push_str("\r\n");
    out.write_all(head.as_bytes())?;
    if req.method != "HEAD" {
        out.write_all(body)?;
    }
    out.flush()
}

fn hub_error(
    out: &mut TcpStream,
    req: &Req,
    status: &str,
    code: &str,
    message: &str,
) -> std::io::Result<()> {
    let body = json!({ "error": message }).to_string();
    let headers = vec![
        ("X-Error-Code".to_string(), code.to_string()),
        ("X-Error-Message".to_string(), message.to_string()),
        ("Content-Type".to_string(), "application/json".to_string()),
    ];
    respond(out, req, status, &headers, body.as_bytes())
}

fn route(req: &Req, is_cdn: bool, state: &State, out: &mut TcpStream) -> std::io::Result<()> {
    if let Some(sha) = req.path.strip_prefix("/cdn/") {
        return cdn(req, sha, state, out);
    }
    if is_cdn {
        return hub_error(
            out,
            req,
            "404 Not Found",
            "EntryNotFound",
            "the CDN serves only /cdn/",
        );
    }
    let segs: Vec<&str> = req.path.trim_start_matches('/').split('/').collect();
    let (id, rev, file, api) = match segs.as_slice() {
        ["api", "models", org, name, "revision", rev] => {
            (format!("{org}/{name}"), decode(rev), String::new(), true)
        }
        [org, name, "resolve", rev, file @ ..] if !file.is_empty() => (
            format!("{org}/{name}"),
            decode(rev),
            decode(&file.join("/")),
            false,
        ),
        _ => return hub_error(out, req, "404 Not Found", "", "no such endpoint"),
    };
    let Some(repo) = state.repos.iter().find(|r| r.id == id) else {
        // The hub answers 401 for a repository it does not know (or will not show).
        return hub_error(
            out,
            req,
            "401 Unauthorized",
            "RepoNotFound",
            "Repository Not Found",
        );
    };
    // As on the hub, a gated repository's listing is public; its files are not.
    if let (Some(token), false) = (&repo.token, api) {
        match &req.auth {
            None => {
                return hub_error(out, req, "401 Unauthorized", "GatedRepo",
                    &format!("Access to model {id} is restricted. You must have access to it and be authenticated to access it. Please log in."));
            }
            Some(a) if *a != format!("Bearer {token}") => {
                return hub_error(out, req, "403 Forbidden", "GatedRepo",
                    &format!("Access to model {id} is restricted and you are not in the authorized list."));
            }
            Some(_) => {}
        }
    }
    if rev != repo.commit && !repo.refs.contains(&rev) {
        return hub_error(
            out,
            req,
            "404 Not Found",
            "RevisionNotFound",
            &format!("Invalid rev id: {rev}"),
        );
    }
    if api {
        let siblings: Vec<Value> = repo
            .files
            .iter()
            .map(|(name, data)| {
                let mut v = json!({ "rfilename": name, "size": data.len() });
                if is_lfs(name) {
                    v["lfs"] = json!({ "sha256": sha256_hex(data), "size": data.len(), "pointerSize": 134 });
                }
                v
            })
            .collect();
        let body = json!({ "id": id, "modelId": id, "sha": repo.commit, "private": false,
            "gated": if repo.token.is_some() { json!("manual") } else { json!(false) },
            "siblings": siblings });
        let headers = vec![("Content-Type".to_string(), "application/json".to_string())];
        return respond(out, req, "200 OK", &headers, body.to_string().as_bytes());
    }
    let Some(data) = repo.files.get(&file) else {
        return hub_error(
            out,
            req,
            "404 Not Found",
            "EntryNotFound",
            &format!("{file} does not exist on \"{rev}\""),
        );
    };
    let mut headers = vec![("X-Repo-Commit".to_string(), repo.commit.clone())];
    if is_lfs(&file) {
        let sha = sha256_hex(data);
        let location = if repo.cdn_elsewhere {
            format!("http://127.0.0.1:{}/cdn/{sha}", state.cdn_port)
        } else {
            format!("/cdn/{sha}")
        };
        let announced = match &state.faults.lock().unwrap().size {
            Some((f, n)) if *f == file => *n,
            _ => data.len() as u64,
        };
        headers.extend([
            ("ETag".to_string(), format!("\"{sha}\"")),
            ("X-Linked-Etag".to_string(), format!("\"{sha}\"")),
            ("X-Linked-Size".to_string(), announced.to_string()),
            ("Location".to_string(), location),
        ]);
        return respond(out, req, "302 Found", &headers, b"");
    }
    headers.push(("ETag".to_string(), format!("\"{}\"", small_etag(data))));
    if req.method == "HEAD" {
        headers.push(("Content-Length".to_string(), data.len().to_string()));
        return respond(out, req, "200 OK", &headers, b"");
    }
    respond(out, req, "200 OK", &headers, data)
}

/// The CDN: file bytes by sha256, `Range: bytes=N-` answered with 206, faults applied.
fn cdn(req: &Req, sha: &str, state: &State, out: &mut TcpStream) -> std::io::Result<()> {
    let found = state
        .repos
        .iter()
        .flat_map(|r| r.files.iter())
        .find(|(_, d)| sha256_hex(d) == sha);
    let Some((name, data)) = found else {
        return respond(out, req, "404 Not Found", &vec![], b"");
    };
    let mut data = data.clone();
    let mut drop_after = None;
    let mut dribble = None;
    {
        let mut f = state.faults.lock().unwrap();
        if let Some((file, every)) = &f.dribble {
            if file == name && req.method == "GET" {
                dribble = Some(*every);
            }
        }
        if f.corrupt.as_deref() == Some(name.as_str()) {
            let mid = data.len() / 2;
            data[mid] ^= 0xff;
        }
        if let Some((file, bytes, times)) = &mut f.drop {
            if file == name && *times > 0 && req.method == "GET" {
                *times -= 1;
                drop_after = Some(*bytes);
            }
        }
    }
    let len = data.len();
    let from = req
        .range
        .as_deref()
        .and_then(|r| r.strip_prefix("bytes="))
        .and_then(|r| r.strip_suffix('-'))
        .and_then(|n| n.parse::<usize>().ok());
    let (status, body, mut headers): (&str, &[u8], Headers) = match from {
        Some(n) if n >= len => {
            let h = vec![("Content-Range".to_string(), format!("bytes */{len}"))];
            return respond(out, req, "416 Range Not Satisfiable", &h, b"");
        }
        Some(n) => (
            "206 Partial Content",
            &data[n..],
            vec![(
                "Content-Range".to_string(),
                format!("bytes {n}-{}/{len}", len - 1),
            )],
        ),
        None => ("200 OK", &data[..], vec![]),
    };
    headers.push(("ETag".to_string(), format!("\"{sha}\"")));
    if req.method == "HEAD" {
        headers.push(("Content-Length".to_string(), body.len().to_string()));
        return respond(out, req, status, &headers, b"");
    }
    if let Some(every) = dribble {
        // The whole body announced, then one byte per `every` until the client leaves.
        headers.push(("Content-Length".to_string(), body.len().to_string()));
        let mut head = format!("HTTP/1.1 {status}\r\nConnection: close\r\n");
        for (k, v) in &headers {
            head.push_str(&format!("{k}: {v}\r\n"));
        }
        head.push_str("\r\n");
        out.write_all(head.as_bytes())?;
        let start = Instant::now();
        for b in body.iter().take(200) {
            out.write_all(&[*b])?;
            out.flush()?;
            std::thread::sleep(every);
            if start.elapsed() > Duration::from_secs(30) {
                break;
            }
        }
        return out.shutdown(std::net::Shutdown::Both);
    }
    match drop_after {
        // Announce the whole body, send part of it, close: a dropped connection.
        Some(k) if k < body.len() => {
            headers.push(("Content-Length".to_string(), body.len().to_string()));
            let mut head = format!("HTTP/1.1 {status}\r\nConnection: close\r\n");
            for (k, v) in &headers {
                head.push_str(&format!("{k}: {v}\r\n"));
            }
            head.push_str("\r\n");
            out.write_all(head.as_bytes())?;
            out.write_all(&body[..k])?;
            out.flush()?;
            out.shutdown(std::net::Shutdown::Both)
        }
        _ => respond(out, req, status, &headers, body),
    }
}

// ---------------------------------------------------------------------------------
// Fixtures.

const COMMIT: &str = "0123456789abcdef0123456789abcdef01234567";
const SHARD1: &str = "model-00001-of-00002.safetensors";
const SHARD2: &str = "model-00002-of-00002.safetensors";

/// A tiny Qwen3-VL-4B (2 bf16 shards) as a hub repository, with the small files a
/// real one has and files gse must not download (other weight formats, dotfiles).
fn tiny_repo(t: &Path, id: &str) -> Repo {
    let model = t.join("synth-model");
    if !model.is_dir() {
        synth(&model, "bf16", 2, 7, 2);
    }
    let mut files = BTreeMap::new();
    for e in std::fs::read_dir(&model).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        // The weights and configs; the repo's small files are the ones below (synth's
        // own tokenizer and processor files left out, so the request counts stay).
        let synth_extra = [
            "tokenizer.json",
            "tokenizer_config.json",
            "chat_template.jinja",
            "preprocessor_config.json",
            "video_preprocessor_config.json",
        ];
        if !name.starts_with('.') && !synth_extra.contains(&name.as_str()) {
            files.insert(name, std::fs::read(&p).unwrap());
        }
    }
    files.insert(
        "tokenizer.json".into(),
        br#"{"version": "1.0", "model": {}}"#.to_vec(),
    );
    files.insert("README.md".into(), b"# tiny\n".to_vec());
    files.insert("pytorch_model.bin".into(), vec![7u8; 4096]);
    files.insert("onnx/model.onnx".into(), vec![9u8; 1024]);
    // A sentence-transformers module folder, which init's base/ carries.
    files.insert(
        "modules.json".into(),
        br#"[{"idx":0,"name":"0","path":"","type":"sentence_transformers.models.Transformer"},
             {"idx":1,"name":"1","path":"1_Pooling","type":"sentence_transformers.models.Pooling"}]"#
            .to_vec(),
    );
    files.insert(
        "1_Pooling/config.json".into(),
        br#"{"pooling_mode_mean_tokens": true}"#.to_vec(),
    );
    files.insert(
        ".gitattributes".into(),
        b"*.safetensors filter=lfs\n".to_vec(),
    );
    Repo {
        id: id.into(),
        commit: COMMIT.into(),
        refs: vec!["main".into(), "v1.0".into(), "refs/pr/1".into()],
        files,
        token: None,
        cdn_elsewhere: false,
    }
}

/// `gse ARGS` against the stand-in at `endpoint`, the cache in `cache`, online.
fn hub_cmd(cwd: &Path, endpoint: &str, cache: &Path, args: &[&str]) -> Command {
    let mut c = gse_cmd(cwd);
    c.env_remove("HF_HUB_OFFLINE")
        .env("HF_ENDPOINT", endpoint)
        .env("HF_HUB_CACHE", cache)
        .env("NO_PROXY", "127.0.0.1")
        .env("no_proxy", "127.0.0.1");
    for v in [
        "HTTP_PROXY",
        "HTTPS_PROXY",
        "ALL_PROXY",
        "http_proxy",
        "https_proxy",
        "all_proxy",
    ] {
        c.env_remove(v);
    }
    c.args(args);
    c
}

fn hub_run(cwd: &Path, endpoint: &str, cache: &Path, args: &[&str]) -> Run {
    run_cmd(hub_cmd(cwd, endpoint, cache, args))
}

fn inspect_json(cwd: &Path, endpoint: &str, cache: &Path, extra: &[&str]) -> Run {
    let mut args = vec!["inspect", "Org/Tiny", "--output-format", "json"];
    args.extend_from_slice(extra);
    hub_run(cwd, endpoint, cache, &args)
}

fn tensors_of(stdout: &str) -> Value {
    let v: Value = serde_json::from_str(stdout).unwrap();
    v["tensors"].clone()
}

fn repo_dir(cache: &Path, id: &str) -> PathBuf {
    cache.join(format!("models--{}", id.replace('/', "--")))
}

/// Every `*.incomplete` under `dir`.
fn incompletes(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd {
            let p = e.unwrap().path();
            if p.is_dir() {
                out.extend(incompletes(&p));
            } else if p.to_string_lossy().ends_with(".incomplete") {
                out.push(p);
            }
        }
    }
    out
}

fn resolve_gets(reqs: &[Req], file: &str) -> usize {
    reqs.iter()
        .filter(|r| r.method == "GET" && r.path.ends_with(&format!("/resolve/{COMMIT}/{file}")))
        .count()
}

// ---------------------------------------------------------------------------------
// Tests.

#[test]
fn a_first_download_fills_the_standard_cache_and_a_second_run_asks_nothing() {
    let tmp = tmp();
    let t = tmp.path();
    let repo = tiny_repo(t, "Org/Tiny");
    let server = Server::start(vec![repo.clone()]);
    let (ep, cache) = (server.endpoint(), t.join("cache"));

    // `gse init ID`, the first command a user types, downloads what it needs.
    let out = t.join("adapter");
    let mut args = vec!["-q", "init", "Org/Tiny", "--out", s(&out)];
    let targets = common::target_args();
    args.extend(targets.iter().map(String::as_str));
    hub_run(t, &ep, &cache, &args).ok();
    let first = server.requests();
    assert!(!first.is_empty());

    // The standard layout: refs/main, relative symlinks into blobs/<etag>.
    let rd = repo_dir(&cache, "Org/Tiny");
    assert_eq!(
        std::fs::read_to_string(rd.join("refs/main")).unwrap(),
        COMMIT
    );
    let snap = rd.join("snapshots").join(COMMIT);
    let wanted = [
        "config.json",
        "generation_config.json",
        "model.safetensors.index.json",
        SHARD1,
        SHARD2,
        "tokenizer.json",
        "README.md",
        "modules.json",
        "1_Pooling/config.json",
    ];
    for name in wanted {
        let data = &repo.files[name];
        let etag = if is_lfs(name) {
            sha256_hex(data)
        } else {
            small_etag(data)
        };
        let link = std::fs::read_link(snap.join(name)).unwrap();
        let up = if name.contains('/') {
            "../../../blobs"
        } else {
            "../../blobs"
        };
        assert_eq!(link, Path::new(up).join(&etag), "{name}");
        assert_eq!(
            &std::fs::read(rd.join("blobs").join(&etag)).unwrap(),
            data,
            "{name}"
        );
    }
    let mut present: Vec<String> = std::fs::read_dir(&snap)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    present.sort();
    let mut expected: Vec<String> = wanted
        .iter()
        .map(|s| s.split('/').next().unwrap().to_string())
        .collect();
    expected.sort();
    assert_eq!(present, expected, "only what gse needs is downloaded");
    assert!(incompletes(&cache).is_empty());
    // Nothing else was asked for, and LFS files came through the CDN redirect.
    for r in &first {
        for never in ["pytorch_model.bin", "onnx/", ".gitattributes"] {
            assert!(!r.path.contains(never), "{r:?}");
        }
    }
    for shard in [SHARD1, SHARD2] {
        let sha = sha256_hex(&repo.files[shard]);
        assert!(first
            .iter()
            .any(|r| r.method == "GET" && r.path == format!("/cdn/{sha}")));
    }
    // The backbone written from the download carries the small files.
    for name in [
        "tokenizer.json",
        "README.md",
        "config.json",
        "1_Pooling/config.json",
    ] {
        assert_eq!(
            &std::fs::read(out.join("base").join(name)).unwrap(),
            &repo.files[name]
        );
    }

    // Later runs: no request at all, by branch, tag-less commit, and for another verb.
    server.clear_log();
    let inspected = inspect_json(t, &ep, &cache, &[]).ok();
    let direct = common::gse(
        t,
        &[
            "inspect",
            s(&t.join("synth-model")),
            "--output-format",
            "json",
        ],
    )
    .ok();
    assert_eq!(tensors_of(&inspected), tensors_of(&direct));
    inspect_json(t, &ep, &cache, &["--revision", COMMIT]).ok();
    hub_run(t, &ep, &cache, &["budget", "Org/Tiny"]).ok();
    assert!(server.requests().is_empty(), "{:?}", server.requests());

    // A tag resolves to the same commit: only its listing is asked for, and its ref
    // is written.
    inspect_json(t, &ep, &cache, &["--revision", "v1.0"]).ok();
    assert_eq!(
        std::fs::read_to_string(rd.join("refs/v1.0")).unwrap(),
        COMMIT
    );
    let reqs = server.requests();
    assert!(
        reqs.iter().all(|r| r.path.starts_with("/api/models/")),
        "{reqs:?}"
    );
    // A revision with slashes is percent-encoded in the request and is a path under
    // refs/, as huggingface_hub writes it.
    inspect_json(t, &ep, &cache, &["--revision", "refs/pr/1"]).ok();
    assert_eq!(
        std::fs::read_to_string(rd.join("refs/refs/pr/1")).unwrap(),
        COMMIT
    );
    assert!(server
        .requests()
        .iter()
        .any(|r| r.path == "/api/models/Org/Tiny/revision/refs%2Fpr%2F1"));
    // A file removed from the snapshot is downloaded again, and only that file.
    std::fs::remove_file(snap.join(SHARD2)).unwrap();
    server.clear_log();
    inspect_json(t, &ep, &cache, &[]).ok();
    let reqs = server.requests();
    let files: Vec<&str> = reqs
        .iter()
        .filter(|r| r.path.contains("/resolve/"))
        .map(|r| r.path.as_str())
        .collect();
    assert!(files.iter().all(|p| p.ends_with(SHARD2)), "{files:?}");
    assert!(!files.is_empty());
    // Its blob was still there: linked again, not downloaded.
    assert!(
        reqs.iter()
            .all(|r| r.method == "HEAD" || r.path.starts_with("/api/")),
        "{reqs:?}"
    );
    assert!(snap.join(SHARD2).is_file());
}

#[test]
fn a_dropped_connection_resumes_with_a_range_request() {
    let tmp = tmp();
    let t = tmp.path();
    let repo = tiny_repo(t, "Org/Tiny");
    let shard = repo.files[SHARD1].clone();
    let sha = sha256_hex(&shard);
    let server = Server::start(vec![repo]);
    let ep = server.endpoint();

    // One drop: the same run resumes where the bytes stopped.
    let cache = t.join("cache-a");
    server.faults().drop = Some((SHARD1.into(), 100_000, 1));
    inspect_json(t, &ep, &cache, &[]).ok();
    let cdn: Vec<Req> = server
        .requests()
        .into_iter()
        .filter(|r| r.path == format!("/cdn/{sha}"))
        .collect();
    assert_eq!(cdn.len(), 2, "{cdn:?}");
    assert_eq!(cdn[0].range, None);
    assert_eq!(cdn[1].range.as_deref(), Some("bytes=100000-"));
    let blob = repo_dir(&cache, "Org/Tiny").join("blobs").join(&sha);
    assert_eq!(std::fs::read(&blob).unwrap(), shard);
    assert!(incompletes(&cache).is_empty());

    // More drops than one run tolerates: the run fails, the partial file stays under
    // its .incomplete name (never the blob's), and the next run resumes it.
    let cache = t.join("cache-b");
    server.faults().drop = Some((SHARD1.into(), 100_000, 1000));
    server.clear_log();
    let err = inspect_json(t, &ep, &cache, &[]).fails();
    assert!(
        err.contains(&format!("download of `{SHARD1}` stopped at")),
        "{err}"
    );
    assert!(err.contains("resumes from"), "{err}");
    let blobs = repo_dir(&cache, "Org/Tiny").join("blobs");
    let part = blobs.join(format!("{sha}.incomplete"));
    let kept = std::fs::read(&part).unwrap();
    assert!(!kept.is_empty() && kept.len() < shard.len());
    assert_eq!(kept, shard[..kept.len()]);
    assert!(!blobs.join(&sha).exists());
    assert!(!repo_dir(&cache, "Org/Tiny")
        .join("snapshots")
        .join(COMMIT)
        .join(SHARD1)
        .exists());
    server.faults().drop = None;
    server.clear_log();
    inspect_json(t, &ep, &cache, &[]).ok();
    let cdn: Vec<Req> = server
        .requests()
        .into_iter()
        .filter(|r| r.path == format!("/cdn/{sha}"))
        .collect();
    assert_eq!(cdn.len(), 1, "{cdn:?}");
    assert_eq!(cdn[0].range, Some(format!("bytes={}-", kept.len())));
    assert_eq!(std::fs::read(blobs.join(&sha)).unwrap(), shard);
    assert!(!part.exists());
}

#[test]
fn a_corrupted_download_is_caught_by_its_hash() {
    let tmp = tmp();
    let t = tmp.path();
    let repo = tiny_repo(t, "Org/Tiny");
    let shard = repo.files[SHARD2].clone();
    let expected = sha256_hex(&shard);
    let mut bad = shard.clone();
    bad[shard.len() / 2] ^= 0xff;
    let actual = sha256_hex(&bad);
    let server = Server::start(vec![repo]);
    let (ep, cache) = (server.endpoint(), t.join("cache"));

    server.faults().corrupt = Some(SHARD2.into());
    let err = inspect_json(t, &ep, &cache, &[]).fails();
    assert!(err.contains(&format!("`{SHARD2}`")), "{err}");
    assert!(err.contains(&expected) && err.contains(&actual), "{err}");
    let rd = repo_dir(&cache, "Org/Tiny");
    assert!(!rd.join("blobs").join(&expected).exists());
    assert!(
        incompletes(&cache).is_empty(),
        "the corrupted partial file is removed"
    );
    assert!(std::fs::symlink_metadata(rd.join("snapshots").join(COMMIT).join(SHARD2)).is_err());
    // Nothing is mistaken for complete: the next run fetches the file again.
    server.faults().corrupt = None;
    server.clear_log();
    inspect_json(t, &ep, &cache, &[]).ok();
    assert_eq!(resolve_gets(&server.requests(), SHARD2), 1);
    assert_eq!(resolve_gets(&server.requests(), SHARD1), 0);
    assert_eq!(
        std::fs::read(rd.join("blobs").join(&expected)).unwrap(),
        shard
    );

    // A partial file another tool left is resumed; when the whole does not hash to
    // the hub's sha256 it is kept (gse did not create it), and the hint says so.
    let cache = t.join("cache-foreign");
    let blobs = repo_dir(&cache, "Org/Tiny").join("blobs");
    let part = blobs.join(format!("{expected}.incomplete"));
    common::write(&part, vec![0u8; 1000]);
    let err = inspect_json(t, &ep, &cache, &[]).fails();
    assert!(
        err.contains(&format!("`{SHARD2}`")) && err.contains(&expected),
        "{err}"
    );
    assert!(err.contains("was there before this run"), "{err}");
    let kept = std::fs::read(&part).unwrap();
    assert_eq!(kept.len(), shard.len());
    assert_eq!(&kept[..1000], &[0u8; 1000][..]);
    assert_eq!(&kept[1000..], &shard[1000..]);
    assert!(!blobs.join(&expected).exists());
}

#[test]
fn offline_mode_never_touches_the_network() {
    let tmp = tmp();
    let t = tmp.path();
    let server = Server::start(vec![tiny_repo(t, "Org/Tiny")]);
    let (ep, cache) = (server.endpoint(), t.join("cache"));

    for (env, flag) in [
        (Some("1"), None),
        (Some("true"), None),
        (Some("ON"), None),
        (None, Some("--offline")),
    ] {
        let mut c = hub_cmd(t, &ep, &cache, &["inspect", "Org/Tiny"]);
        if let Some(v) = env {
            c.env("HF_HUB_OFFLINE", v);
        }
        if let Some(f) = flag {
            c.arg(f);
        }
        let err = run_cmd(c).fails();
        assert!(
            err.contains("is not in the local Hugging Face cache"),
            "{err}"
        );
        assert!(err.contains("`--offline` or HF_HUB_OFFLINE"), "{err}");
        assert!(err.contains("huggingface-cli download Org/Tiny"), "{err}");
    }
    // HF_HUB_OFFLINE=0 is online, as in huggingface_hub.
    let mut c = hub_cmd(t, &ep, &cache, &["inspect", "Org/Tiny"]);
    assert!(server.requests().is_empty(), "{:?}", server.requests());
    c.env("HF_HUB_OFFLINE", "0");
    run_cmd(c).ok();
    assert!(!server.requests().is_empty());

    // A filled cache works offline; an incomplete one fails offline, naming the file,
    // without a request.
    server.clear_log();
    inspect_json(t, &ep, &cache, &["--offline"]).ok();
    let snap = repo_dir(&cache, "Org/Tiny").join("snapshots").join(COMMIT);
    std::fs::remove_file(snap.join(SHARD1)).unwrap();
    let err = inspect_json(t, &ep, &cache, &["--offline"]).fails();
    assert!(err.contains(SHARD1), "{err}");
    assert!(server.requests().is_empty(), "{:?}", server.requests());
}

#[test]
fn gated_repositories_take_the_token_and_it_never_leaves_the_hub() {
    let tmp = tmp();
    let t = tmp.path();
    let mut repo = tiny_repo(t, "Org/Gated");
    repo.token = Some("hf_granted".into());
    repo.cdn_elsewhere = true;
    let server = Server::start(vec![repo]);
    let ep = server.endpoint();
    let cache = t.join("cache");
    let args = ["inspect", "Org/Gated"];

    let err = hub_run(t, &ep, &cache, &args).fails();
    assert!(
        err.contains("model `Org/Gated` is gated: the hub answered 401"),
        "{err}"
    );
    assert!(
        err.contains("https://huggingface.co/settings/tokens") && err.contains("HF_TOKEN"),
        "{err}"
    );
    let mut c = hub_cmd(t, &ep, &cache, &args);
    c.env("HF_TOKEN", "hf_wrong");
    let err = run_cmd(c).fails();
    assert!(
        err.contains("answered 403") && err.contains("was refused"),
        "{err}"
    );
    assert!(!err.contains("hf_wrong"), "a token is never printed: {err}");

    // The token file ($HF_TOKEN_PATH, else $HF_HOME/token) is read like HF_TOKEN.
    common::write(&t.join("tok"), "hf_granted\n");
    let mut c = hub_cmd(t, &ep, &cache, &args);
    c.env("HF_TOKEN_PATH", t.join("tok"));
    server.clear_log();
    run_cmd(c).ok();
    let reqs = server.requests();
    assert!(
        reqs.iter()
            .filter(|r| !r.cdn_listener)
            .all(|r| r.auth.as_deref() == Some("Bearer hf_granted")),
        "{reqs:?}"
    );
    let cdn: Vec<&Req> = reqs.iter().filter(|r| r.cdn_listener).collect();
    assert!(
        cdn.len() >= 2,
        "LFS files come from the other origin: {reqs:?}"
    );
    assert!(
        cdn.iter().all(|r| r.auth.is_none()),
        "the token went to the CDN: {cdn:?}"
    );

    let cache2 = t.join("cache2");
    common::write(&t.join("home/token"), "hf_granted");
    let mut c = hub_cmd(t, &ep, &cache2, &args);
    c.env("HF_HOME", t.join("home"));
    run_cmd(c).ok();
    assert!(repo_dir(&cache2, "Org/Gated")
        .join("snapshots")
        .join(COMMIT)
        .join(SHARD2)
        .is_file());
}

#[test]
fn unknown_repositories_revisions_and_hosts_are_named() {
    let tmp = tmp();
    let t = tmp.path();
    let server = Server::start(vec![tiny_repo(t, "Org/Tiny")]);
    let (ep, cache) = (server.endpoint(), t.join("cache"));

    let err = hub_run(t, &ep, &cache, &["inspect", "Org/Absent"]).fails();
    assert!(
        err.contains(&format!("model `Org/Absent` was not found on `{ep}`")),
        "{err}"
    );
    let err = inspect_json(t, &ep, &cache, &["--revision", "nope"]).fails();
    assert!(
        err.contains("model `Org/Tiny` has no revision `nope`"),
        "{err}"
    );
    assert!(
        err.contains("branch, a tag or a full 40-hex commit"),
        "{err}"
    );
    // Nothing was written for a failed lookup.
    assert!(!repo_dir(&cache, "Org/Tiny").exists());

    // No server listening: the error names the endpoint and says what works offline.
    let closed = TcpListener::bind("127.0.0.1:0").unwrap();
    let dead = format!("http://127.0.0.1:{}", closed.local_addr().unwrap().port());
    drop(closed);
    let err = inspect_json(t, &dead, &cache, &[]).fails();
    assert!(
        err.contains(&format!("cannot reach the Hugging Face hub at `{dead}`")),
        "{err}"
    );
    assert!(
        err.contains("`--offline`") && err.contains("local cache"),
        "{err}"
    );
}

#[test]
fn planted_directory_symlinks_in_a_shared_cache_are_refused() {
    let tmp = tmp();
    let t = tmp.path();
    let server = Server::start(vec![tiny_repo(t, "Org/Tiny")]);
    let ep = server.endpoint();
    for (i, rel) in [
        "models--Org--Tiny",
        "models--Org--Tiny/blobs",
        "models--Org--Tiny/refs",
        "models--Org--Tiny/snapshots",
        ".locks",
    ]
    .iter()
    .enumerate()
    {
        let cache = t.join(format!("cache-{i}"));
        let elsewhere = t.join(format!("elsewhere-{i}"));
        std::fs::create_dir_all(&elsewhere).unwrap();
        let link = cache.join(rel);
        std::fs::create_dir_all(link.parent().unwrap()).unwrap();
        std::os::unix::fs::symlink(&elsewhere, &link).unwrap();
        let err = inspect_json(t, &ep, &cache, &[]).fails();
        assert!(
            err.contains("refusing to write into the Hugging Face cache through")
                && err.contains(&format!("{}`", link.display())),
            "{rel}: {err}"
        );
        assert_eq!(
            std::fs::read_dir(&elsewhere).unwrap().count(),
            0,
            "{rel}: wrote outside the cache"
        );
    }
}

#[test]
fn a_body_dribbled_below_the_minimum_rate_fails_naming_the_file() {
    let tmp = tmp();
    let t = tmp.path();
    let server = Server::start(vec![tiny_repo(t, "Org/Tiny")]);
    let (ep, cache) = (server.endpoint(), t.join("cache"));
    server.faults().dribble = Some((SHARD1.into(), Duration::from_millis(50)));
    let mut c = hub_cmd(t, &ep, &cache, &["inspect", "Org/Tiny"]);
    c.env("GSE_HUB_MIN_RATE", "10000")
        .env("GSE_HUB_RATE_WINDOW", "1");
    let start = Instant::now();
    let err = run_cmd(c).fails();
    // Four attempts of about one window each, never the 60 s per-read timeout.
    assert!(
        start.elapsed() < Duration::from_secs(25),
        "{:?}",
        start.elapsed()
    );
    assert!(
        err.contains(&format!("download of `{SHARD1}` stopped at"))
            && err.contains("minimum of 10000 bytes per second"),
        "{err}"
    );
}

#[test]
fn implausible_indexes_and_sizes_are_refused_before_any_download() {
    let tmp = tmp();
    let t = tmp.path();
    let mut repo = tiny_repo(t, "Org/Tiny");
    let server_sizes = {
        let server = Server::start(vec![repo.clone()]);
        let (ep, cache) = (server.endpoint(), t.join("cache-size"));
        server.faults().size = Some((SHARD1.into(), 1_000_000_000_000_000_000));
        let err = inspect_json(t, &ep, &cache, &[]).fails();
        assert!(
            err.contains("announces 1000000000000000000 bytes") && err.contains(SHARD1),
            "{err}"
        );
        assert!(!err.contains("not enough space"), "{err}");
        server.requests().len()
    };
    assert!(server_sizes < 20, "{server_sizes} requests");
    // An index naming 3,000 shards: refused once the index is read.
    let weight_map: serde_json::Map<String, Value> = (0..3000)
        .map(|i| {
            (
                format!("t{i}"),
                json!(format!("model-{:05}-of-03000.safetensors", i + 1)),
            )
        })
        .collect();
    repo.files.insert(
        "model.safetensors.index.json".into(),
        json!({"metadata": {}, "weight_map": weight_map})
            .to_string()
            .into_bytes(),
    );
    let server = Server::start(vec![repo]);
    let (ep, cache) = (server.endpoint(), t.join("cache-index"));
    let err = inspect_json(t, &ep, &cache, &[]).fails();
    assert!(
        err.contains("names 3000 shard files, more than the 2048"),
        "{err}"
    );
    assert!(
        server.requests().len() < 20,
        "{} requests",
        server.requests().len()
    );
}
