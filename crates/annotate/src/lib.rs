//! dfannotate's server: a deepfly dataset over a small local HTTP API, and the page that
//! labels through it (paper §4.3: up to three boxes per map, left to right, each covering
//! navigable space).
//!
//! No lost work: every save goes through deepfly-core's `Dataset::save_label` (validated,
//! written to a temporary file and renamed; an unchanged label is not rewritten); each label
//! has a version (a hash of its file), and a save names the version it was made from — a stale
//! tab gets `409 Conflict` with the current label instead of overwriting it. The server refuses
//! a dataset with errors (and says which), ids that are not the dataset's (so no path
//! traversal: files are only ever found through an id), bodies over [`MAX_BODY`] bytes, and
//! writes from another Origin.
//!
//! Requests are handled by [`Annotator::handle`], a plain function of the request, so the API
//! is tested without sockets; [`Server`] puts it behind tiny_http.

use deepfly_core::boxes::{MAX_BOXES, sort_left_to_right};
use deepfly_core::dataset::{CheckLevel, Dataset, Label, LabelState, valid_id};
use deepfly_core::waypoint::Intrinsics;
use deepfly_infer::net::Network;
use deepfly_infer::pipeline::{Pipeline, Planner};
use serde::{Deserialize, Serialize};
use serde_json::json;
use std::path::Path;
use std::sync::{Arc, Mutex};

/// The largest request body accepted (a label is a few hundred bytes).
pub const MAX_BODY: usize = 64 * 1024;

/// The labelling page, embedded: plain HTML, CSS and JavaScript, no build step.
pub const INDEX_HTML: &str = include_str!("index.html");

/// Why the server will not start.
#[derive(Debug, thiserror::Error)]
pub enum AnnotateError {
    #[error("{0}")]
    Dataset(#[from] deepfly_core::dataset::DatasetError),
    #[error("suggestions: {0}")]
    Suggest(String),
    #[error("the dataset at {root} has {count} error(s) dfannotate cannot safely keep:\n{list}")]
    Broken {
        root: String,
        count: usize,
        list: String,
    },
}

/// One HTTP request, as far as the API cares.
#[derive(Debug, Clone, Copy)]
pub struct Request<'a> {
    pub method: &'a str,
    /// Path and query, as sent.
    pub url: &'a str,
    pub host: Option<&'a str>,
    pub origin: Option<&'a str>,
    pub body: &'a [u8],
}

/// What goes back.
#[derive(Debug, Clone, PartialEq)]
pub struct Reply {
    pub status: u16,
    pub content_type: &'static str,
    pub body: Vec<u8>,
    pub headers: Vec<(&'static str, String)>,
}

impl Reply {
    fn json(status: u16, v: serde_json::Value) -> Reply {
        Reply {
            status,
            content_type: "application/json",
            body: serde_json::to_vec(&v).expect("JSON values serialise"),
            headers: vec![("Cache-Control", "no-store".into())],
        }
    }

    fn error(status: u16, message: impl Into<String>) -> Reply {
        Reply::json(status, json!({ "error": message.into() }))
    }

    /// The JSON body, for tests and clients.
    pub fn value(&self) -> serde_json::Value {
        serde_json::from_slice(&self.body).unwrap_or(serde_json::Value::Null)
    }
}

/// A save: the label, and the version of the label it was made from.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Save {
    version: String,
    label: Label,
}

#[derive(Debug, Serialize)]
struct Item<'a> {
    id: &'a str,
    split: &'a str,
    state: LabelState,
    boxes: usize,
    flagged: bool,
}

/// A label's version: FNV-1a (64 bit) of its file, "0" when there is no file yet.
pub fn version_of(bytes: Option<&[u8]>) -> String {
    let Some(b) = bytes else {
        return "0".into();
    };
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &x in b {
        h ^= x as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    format!("{h:016x}")
}

/// Where suggested boxes come from.
#[derive(Debug, Clone, PartialEq)]
pub enum Suggest {
    /// deepfly-sim's automatic labeller (§4.3's rules) on the map.
    Auto,
    /// A model exported by `dftrain export`, through deepfly-infer's lean runtime.
    Model(std::path::PathBuf),
}

impl std::str::FromStr for Suggest {
    type Err = std::convert::Infallible;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(if s == "auto" {
            Suggest::Auto
        } else {
            Suggest::Model(s.into())
        })
    }
}

/// A dataset being labelled.
pub struct Annotator {
    ds: Mutex<Dataset>,
    name: String,
    /// The planner that suggests boxes, and what it is.
    suggest: Option<(Mutex<Pipeline>, String)>,
}

impl Annotator {
    /// Opens `root` after a check of its manifest and labels (what a save could damage) —
    /// images are read only when asked for, so 12,000 maps open in a moment; errors (not
    /// warnings) refuse, listed.
    pub fn open(root: &Path) -> Result<Annotator, AnnotateError> {
        let (ds, report) = Dataset::check(root, CheckLevel::Labels);
        if report.errors() > 0 || ds.is_none() {
            let list = report
                .problems
                .iter()
                .filter(|p| p.severity() == deepfly_core::dataset::Severity::Error)
                .map(|p| format!("  {p}"))
                .collect::<Vec<_>>()
                .join("\n");
            return Err(AnnotateError::Broken {
                root: root.display().to_string(),
                count: report.errors(),
                list,
            });
        }
        let ds = ds.expect("checked");
        let name = root.file_name().map_or_else(
            || root.display().to_string(),
            |n| n.to_string_lossy().into(),
        );
        Ok(Annotator {
            ds: Mutex::new(ds),
            name,
            suggest: None,
        })
    }

    /// Suggests boxes from `s` (`GET /api/samples/ID/suggest`).
    pub fn with_suggestions(mut self, s: &Suggest) -> Result<Annotator, AnnotateError> {
        let err = |e: &dyn std::fmt::Display| AnnotateError::Suggest(e.to_string());
        let (net, planner, what) = match s {
            Suggest::Auto => (None, Planner::Labeller, "automatic labeller".to_string()),
            Suggest::Model(p) => (
                Some(Network::load(p).map_err(|e| {
                    AnnotateError::Suggest(format!("loading {}: {e}", p.display()))
                })?),
                Planner::Network,
                format!("model {}", p.display()),
            ),
        };
        let p = Pipeline::new(net, planner, Intrinsics::BEBOP1, Default::default())
            .map_err(|e| err(&e))?;
        self.suggest = Some((Mutex::new(p), what));
        Ok(self)
    }

    fn version(ds: &Dataset, id: &str) -> String {
        version_of(std::fs::read(ds.label_path(id)).ok().as_deref())
    }

    /// Answers one request.
    pub fn handle(&self, r: &Request) -> Reply {
        let (path, query) = r.url.split_once('?').unwrap_or((r.url, ""));
        let parts: Vec<&str> = path.trim_start_matches('/').split('/').collect();
        let writes = !matches!(r.method, "GET" | "HEAD");
        if writes && !same_origin(r) {
            return Reply::error(
                403,
                format!(
                    "writes from another origin ({}) are refused",
                    r.origin.unwrap_or("?")
                ),
            );
        }
        if r.body.len() > MAX_BODY {
            return Reply::error(413, format!("bodies over {MAX_BODY} bytes are refused"));
        }
        match (r.method, parts.as_slice()) {
            ("GET", [""]) => Reply {
                status: 200,
                content_type: "text/html; charset=utf-8",
                body: INDEX_HTML.as_bytes().to_vec(),
                headers: vec![("Cache-Control", "no-cache".into())],
            },
            ("GET", ["api", "dataset"]) => self.dataset(),
            ("GET", ["api", "samples"]) => self.list(query),
            ("GET", ["api", "samples", id, "map.png"]) => self.map(id),
            ("GET", ["api", "samples", id, "label"]) => self.label(id),
            ("GET", ["api", "samples", id, "suggest"]) => self.suggestion(id),
            ("PUT", ["api", "samples", id, "label"]) => self.save(id, r.body),
            // Known places, other methods.
            (_, [""] | ["api", "dataset"] | ["api", "samples"])
            | (_, ["api", "samples", _, "map.png" | "label" | "suggest"]) => {
                Reply::error(405, format!("{} {path}: not allowed", r.method))
            }
            _ => Reply::error(404, format!("{path}: not found")),
        }
    }

    fn dataset(&self) -> Reply {
        let ds = self.ds.lock().expect("dataset");
        let count =
            |f: &dyn Fn(&Label) -> bool| ds.samples().iter().filter(|s| f(&s.label)).count();
        Reply::json(
            200,
            json!({
                "name": self.name,
                "width": ds.size().width,
                "height": ds.size().height,
                "total": ds.samples().len(),
                "labelled": count(&|l| l.state.has_answer()),
                "verified": count(&|l| l.state == LabelState::Verified),
                "unlabelled": count(&|l| l.state == LabelState::Unlabelled),
                "flagged": count(&|l| l.flagged),
                "max_boxes": MAX_BOXES,
            }),
        )
    }

    /// `?offset=&limit=&filter=all|unlabelled|unverified|flagged`: a page of the listing.
    fn list(&self, query: &str) -> Reply {
        let (mut offset, mut limit, mut filter) = (0usize, 100usize, "all");
        for kv in query.split('&').filter(|s| !s.is_empty()) {
            let (k, v) = kv.split_once('=').unwrap_or((kv, ""));
            let bad = || Reply::error(400, format!("query {kv}: not a number"));
            match k {
                "offset" => match v.parse() {
                    Ok(n) => offset = n,
                    Err(_) => return bad(),
                },
                "limit" => match v.parse::<usize>() {
                    Ok(n) => limit = n.min(1000),
                    Err(_) => return bad(),
                },
                "filter" => filter = v,
                _ => return Reply::error(400, format!("query {kv}: unknown key {k}")),
            }
        }
        let keep: fn(&Label) -> bool = match filter {
            "all" => |_| true,
            "unlabelled" => |l| l.state == LabelState::Unlabelled,
            "unverified" => |l| l.state != LabelState::Verified,
            "flagged" => |l| l.flagged,
            other => {
                return Reply::error(
                    400,
                    format!("filter {other}: expected all, unlabelled, unverified or flagged"),
                );
            }
        };
        let ds = self.ds.lock().expect("dataset");
        let matching: Vec<Item> = ds
            .samples()
            .iter()
            .filter(|s| keep(&s.label))
            .map(|s| Item {
                id: &s.id,
                split: &s.split,
                state: s.label.state,
                boxes: s.label.boxes.len(),
                flagged: s.label.flagged,
            })
            .collect();
        let total = matching.len();
        let page: Vec<&Item> = matching.iter().skip(offset).take(limit).collect();
        Reply::json(
            200,
            json!({ "total": total, "offset": offset, "items": page }),
        )
    }

    /// The sample's id, if it is one of the dataset's (the only way to a file).
    fn known<'a>(&self, ds: &Dataset, id: &'a str) -> Result<&'a str, Reply> {
        if valid_id(id) && ds.sample(id).is_some() {
            Ok(id)
        } else {
            Err(Reply::error(
                404,
                format!("{id:?}: no such map in this dataset"),
            ))
        }
    }

    fn map(&self, id: &str) -> Reply {
        let ds = self.ds.lock().expect("dataset");
        let id = match self.known(&ds, id) {
            Ok(id) => id,
            Err(r) => return r,
        };
        let path = ds.map_path(id);
        drop(ds);
        match std::fs::read(&path) {
            Ok(bytes) => Reply {
                status: 200,
                content_type: "image/png",
                headers: vec![
                    ("Cache-Control", "private, max-age=86400".into()),
                    ("ETag", format!("\"{}\"", version_of(Some(&bytes)))),
                ],
                body: bytes,
            },
            Err(e) => Reply::error(500, format!("reading the map of {id}: {e}")),
        }
    }

    fn label(&self, id: &str) -> Reply {
        let ds = self.ds.lock().expect("dataset");
        let id = match self.known(&ds, id) {
            Ok(id) => id,
            Err(r) => return r,
        };
        let label = &ds.sample(id).expect("known").label;
        Reply::json(
            200,
            json!({ "label": label, "version": Self::version(&ds, id) }),
        )
    }

    /// The suggested boxes for a map, left to right; the page draws them apart from the
    /// human ones and adds only those accepted.
    fn suggestion(&self, id: &str) -> Reply {
        let Some((pipeline, what)) = &self.suggest else {
            return Reply::error(
                404,
                "no suggestions: the server was started without --suggest",
            );
        };
        let ds = self.ds.lock().expect("dataset");
        let id = match self.known(&ds, id) {
            Ok(id) => id,
            Err(r) => return r,
        };
        let map = match ds.load_map(id) {
            Ok(m) => m,
            Err(e) => return Reply::error(500, e.to_string()),
        };
        drop(ds);
        let mut times = Default::default();
        match pipeline.lock().expect("pipeline").decide(&map, &mut times) {
            Ok(d) => Reply::json(
                200,
                json!({ "source": what, "boxes": d.boxes, "order_ok": d.order.is_ok() }),
            ),
            Err(e) => Reply::error(500, format!("suggesting boxes for {id}: {e}")),
        }
    }

    fn save(&self, id: &str, body: &[u8]) -> Reply {
        let mut ds = self.ds.lock().expect("dataset");
        let id = match self.known(&ds, id) {
            Ok(id) => id,
            Err(r) => return r,
        };
        let save: Save = match serde_json::from_slice(body) {
            Ok(s) => s,
            Err(e) => return Reply::error(400, format!("the save is not a label: {e}")),
        };
        let current = Self::version(&ds, id);
        if save.version != current {
            let label = &ds.sample(id).expect("known").label;
            return Reply::json(
                409,
                json!({
                    "error": "this map was saved elsewhere since you loaded it; nothing was overwritten",
                    "label": label,
                    "version": current,
                }),
            );
        }
        let mut label = save.label;
        if label.boxes.len() > MAX_BOXES {
            return Reply::error(
                422,
                format!("{} boxes: a map has at most {MAX_BOXES}", label.boxes.len()),
            );
        }
        // Slots are numbered left to right (§4.3); the page shows the stored order.
        sort_left_to_right(&mut label.boxes);
        match ds.save_label(id, &label) {
            Ok(written) => Reply::json(
                200,
                json!({ "label": label, "version": Self::version(&ds, id), "written": written }),
            ),
            Err(e) => Reply::error(422, e.to_string()),
        }
    }
}

/// A write is allowed without an Origin (curl, scripts) or from the page's own origin.
fn same_origin(r: &Request) -> bool {
    match (r.origin, r.host) {
        (None, _) => true,
        (Some(o), Some(h)) => o == format!("http://{h}"),
        (Some(_), None) => false,
    }
}

/// A labelling server bound to its address, not yet answering: bind first so that the real
/// address (port 0 picks a free one) is known before anyone is told where to look.
pub struct Server {
    http: Arc<tiny_http::Server>,
}

impl Server {
    /// Binds `address` (for example `127.0.0.1:8080`; port 0 lets the system choose).
    pub fn bind(address: &str) -> std::io::Result<Self> {
        let http = tiny_http::Server::http(address).map_err(std::io::Error::other)?;
        Ok(Self {
            http: Arc::new(http),
        })
    }

    /// The address actually bound.
    pub fn local_addr(&self) -> std::net::SocketAddr {
        self.http
            .server_addr()
            .to_ip()
            .expect("bound with Server::http, so an IP address")
    }

    /// Answers requests for `annotator` with `threads` workers, until the process ends.
    pub fn run(self, annotator: Arc<Annotator>, threads: usize) {
        let workers: Vec<_> = (0..threads.max(1))
            .map(|_| {
                let (server, a) = (self.http.clone(), annotator.clone());
                std::thread::spawn(move || {
                    for req in server.incoming_requests() {
                        respond(&a, req);
                    }
                })
            })
            .collect();
        for w in workers {
            let _ = w.join();
        }
    }
}

fn respond(a: &Annotator, mut req: tiny_http::Request) {
    let header = |name: &'static str| {
        req.headers()
            .iter()
            .find(|h| h.field.equiv(name))
            .map(|h| h.value.as_str().to_string())
    };
    let (host, origin) = (header("Host"), header("Origin"));
    let too_big = req.body_length().is_some_and(|n| n > MAX_BODY);
    let mut body = Vec::new();
    if !too_big {
        use std::io::Read;
        // One byte more than allowed tells a body without Content-Length is too long.
        let _ = req
            .as_reader()
            .take(MAX_BODY as u64 + 1)
            .read_to_end(&mut body);
    }
    let reply = if too_big {
        Reply::error(413, format!("bodies over {MAX_BODY} bytes are refused"))
    } else {
        let method = req.method().as_str().to_string();
        let url = req.url().to_string();
        a.handle(&Request {
            method: &method,
            url: &url,
            host: host.as_deref(),
            origin: origin.as_deref(),
            body: &body,
        })
    };
    let mut resp = tiny_http::Response::from_data(reply.body).with_status_code(reply.status);
    let ct = tiny_http::Header::from_bytes("Content-Type", reply.content_type).expect("ASCII");
    resp.add_header(ct);
    for (k, v) in reply.headers {
        if let Ok(h) = tiny_http::Header::from_bytes(k, v.as_bytes()) {
            resp.add_header(h);
        }
    }
    // A client that went away is nothing to report.
    let _ = req.respond(resp);
}
