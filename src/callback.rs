//! Webhooks: which callback targets are allowed (http only; no loopback, private or link-local
//! address unless `--callback-allow-private`), the body's HMAC signature, and the sender that
//! works through the durable outbox with exponential backoff. No axum: `http` only calls `check_target`.

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::sync::Arc;
use std::time::Duration;

use hmac::{KeyInit, Mac};
use tokio::sync::watch;

use crate::store::Store;
use crate::store::callbacks::{self, Attempt, Delivery};

/// How the sender behaves (`pointd serve` flags).
#[derive(Debug, Clone)]
pub struct CallbackConfig {
    /// Let callbacks reach loopback, private, link-local and other internal addresses.
    pub allow_private: bool,
    /// The wait before the first retry; each further one doubles it, up to `MAX_BACKOFF`.
    pub backoff: Duration,
    /// How long after the job's change a delivery is retried before it is given up.
    pub retry_for: Duration,
    /// The time limit of one attempt (connect, send, answer).
    pub timeout: Duration,
}

/// The longest wait between two attempts.
pub const MAX_BACKOFF: Duration = Duration::from_secs(3600);

/// Why `ip` may not be a callback target without `--callback-allow-private`, if it may not.
pub fn refused_ip(ip: IpAddr) -> Option<&'static str> {
    match ip {
        IpAddr::V4(v4) => refused_v4(v4),
        IpAddr::V6(v6) => {
            // An IPv4 address dressed as IPv6 reaches the IPv4 host, so it is judged as one.
            if let Some(v4) = v6.to_ipv4_mapped() {
                return refused_v4(v4);
            }
            let s = v6.segments();
            if s[..6] == [0x64, 0xff9b, 0, 0, 0, 0] {
                return refused_v4(Ipv4Addr::new(
                    (s[6] >> 8) as u8,
                    s[6] as u8,
                    (s[7] >> 8) as u8,
                    s[7] as u8,
                ));
            }
            if v6.is_loopback() {
                Some("loopback")
            } else if v6.is_unspecified() {
                Some("unspecified")
            } else if v6.is_multicast() {
                Some("multicast")
            } else if v6.is_unicast_link_local() || (s[0] & 0xffc0) == 0xfec0 {
                Some("link-local")
            } else if v6.is_unique_local() {
                Some("unique-local")
            } else if s[..6] == [0; 6] {
                // IPv4-compatible (::a.b.c.d), deprecated and never a public host.
                Some("reserved")
            } else {
                None
            }
        }
    }
}

fn refused_v4(ip: Ipv4Addr) -> Option<&'static str> {
    let o = ip.octets();
    if ip.is_loopback() {
        Some("loopback")
    } else if ip.is_private() {
        Some("private")
    } else if ip.is_link_local() {
        Some("link-local")
    } else if ip.is_unspecified() || o[0] == 0 {
        Some("unspecified")
    } else if ip.is_multicast() {
        Some("multicast")
    } else if ip.is_broadcast() || o[0] >= 240 {
        Some("reserved")
    } else if o[0] == 100 && (o[1] & 0xc0) == 64 {
        // 100.64.0.0/10, carrier-grade NAT: inside someone's network.
        Some("shared (CGNAT)")
    } else {
        None
    }
}

/// Why `addrs` (what a callback host resolved to) may not be reached, naming the first refused one.
fn refused_any(host: &str, addrs: &[SocketAddr]) -> Option<String> {
    addrs.iter().find_map(|a| {
        refused_ip(a.ip()).map(|why| {
            format!(
                "callback host {host} resolves to {}, a {why} address; an admin may allow such targets with --callback-allow-private",
                a.ip()
            )
        })
    })
}

/// Checks a callback URL when a job is posted: http only, a host, and (unless `allow_private`)
/// every address the host resolves to public. The sender checks again before every attempt, since
/// DNS may answer differently later.
pub async fn check_target(url: &str, allow_private: bool) -> Result<(), String> {
    let u = reqwest::Url::parse(url).map_err(|e| format!("callback.url is not a URL: {e}"))?;
    match u.scheme() {
        "http" => {}
        // This build's HTTP client has no TLS (reqwest without a TLS feature), so an https
        // target could never be delivered: refusing it now beats failing for 24 hours.
        "https" => {
            return Err(
                "callback.url: https targets are not supported by this build (no TLS in its HTTP client); use http, e.g. through a TLS-terminating proxy on your side".into(),
            );
        }
        other => return Err(format!("callback.url must be an http URL, not {other}:")),
    }
    if !u.username().is_empty() || u.password().is_some() {
        return Err("callback.url may not carry credentials; use callback.secret".into());
    }
    if allow_private {
        return u
            .host()
            .map(|_| ())
            .ok_or_else(|| "callback.url has no host".into());
    }
    let addrs = resolve(&u).await?;
    match refused_any(u.host_str().unwrap_or(""), &addrs) {
        Some(why) => Err(why),
        None => Ok(()),
    }
}

/// Every address the URL's host means: itself for an IP literal, else what DNS answers now.
async fn resolve(u: &reqwest::Url) -> Result<Vec<SocketAddr>, String> {
    let port = u.port_or_known_default().unwrap_or(80);
    match u.host() {
        Some(url::Host::Ipv4(ip)) => Ok(vec![SocketAddr::new(IpAddr::V4(ip), port)]),
        Some(url::Host::Ipv6(ip)) => Ok(vec![SocketAddr::new(IpAddr::V6(ip), port)]),
        Some(url::Host::Domain(d)) => {
            let addrs: Vec<SocketAddr> = tokio::net::lookup_host((d, port))
                .await
                .map_err(|e| format!("callback host {d} does not resolve: {e}"))?
                .collect();
            if addrs.is_empty() {
                return Err(format!("callback host {d} resolves to no address"));
            }
            Ok(addrs)
        }
        None => Err("callback.url has no host".into()),
    }
}

/// `sha256=<hex HMAC-SHA256 of body under secret>`, the `X-Pointd-Signature` header.
pub fn signature(secret: &str, body: &[u8]) -> String {
    let mut mac = match hmac::Hmac::<sha2_011::Sha256>::new_from_slice(secret.as_bytes()) {
        Ok(m) => m,
        // HMAC takes a key of any length.
        Err(_) => return String::new(),
    };
    mac.update(body);
    format!("sha256={}", hex::encode(mac.finalize().into_bytes()))
}

/// The wait after the `attempts`-th failed attempt: `base`, doubled each time, at most `MAX_BACKOFF`.
pub fn backoff(base: Duration, attempts: u32) -> Duration {
    let factor = 1u32
        .checked_shl(attempts.saturating_sub(1))
        .unwrap_or(u32::MAX);
    base.saturating_mul(factor).min(MAX_BACKOFF)
}

/// Resolves names for the sender, refusing a name if any address it resolves to is refused:
/// the check happens at connect time, on the addresses actually used (no DNS rebinding window).
struct GuardedResolver;

impl reqwest::dns::Resolve for GuardedResolver {
    fn resolve(&self, name: reqwest::dns::Name) -> reqwest::dns::Resolving {
        let host = name.as_str().to_string();
        Box::pin(async move {
            let addrs: Vec<SocketAddr> =
                tokio::net::lookup_host((host.as_str(), 0)).await?.collect();
            if let Some(why) = refused_any(&host, &addrs) {
                return Err(why.into());
            }
            Ok(Box::new(addrs.into_iter()) as reqwest::dns::Addrs)
        })
    }
}

/// The HTTP client deliveries use: no redirects (a 3xx could point anywhere), no proxy from the
/// environment (it would bypass the address check), and the guarded resolver unless private
/// targets are allowed.
fn client(cfg: &CallbackConfig) -> Result<reqwest::Client, reqwest::Error> {
    let mut b = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .no_proxy()
        .timeout(cfg.timeout)
        .user_agent(concat!("pointd/", env!("CARGO_PKG_VERSION")));
    if !cfg.allow_private {
        b = b.dns_resolver(Arc::new(GuardedResolver));
    }
    b.build()
}

/// One attempt of `d`: 2xx is delivered; anything else (or no answer) is retried later.
async fn attempt(http: &reqwest::Client, cfg: &CallbackConfig, d: &Delivery) -> Attempt {
    let failed = |status: Option<u16>, error: String| {
        let attempts = u32::try_from(d.attempts + 1).unwrap_or(u32::MAX);
        let next = callbacks::now_ms()
            + i64::try_from(backoff(cfg.backoff, attempts).as_millis()).unwrap_or(i64::MAX);
        let deadline = d.created_ms + i64::try_from(cfg.retry_for.as_millis()).unwrap_or(i64::MAX);
        let (next_ms, error) = if next > deadline {
            (None, format!("{error}; gave up after {attempts} attempts"))
        } else {
            (Some(next), error)
        };
        Attempt {
            status,
            error: Some(error),
            next_ms,
        }
    };
    let url = match reqwest::Url::parse(&d.url) {
        Ok(u) => u,
        Err(e) => return failed(None, format!("not a URL: {e}")),
    };
    // The resolver guards names; an IP literal never reaches it.
    if !cfg.allow_private
        && let Some(ip) = match url.host() {
            Some(url::Host::Ipv4(ip)) => Some(IpAddr::V4(ip)),
            Some(url::Host::Ipv6(ip)) => Some(IpAddr::V6(ip)),
            _ => None,
        }
        && let Some(why) = refused_ip(ip)
    {
        return failed(
            None,
            format!("{ip} is a {why} address; an admin may allow it with --callback-allow-private"),
        );
    }
    let mut req = http
        .post(url)
        .header(reqwest::header::CONTENT_TYPE, "application/json")
        .header("X-Pointd-Delivery", &d.id)
        .header("X-Pointd-Event", &d.event)
        .header("X-Pointd-Job", &d.job_id)
        .body(d.body.clone());
    if let Some(secret) = &d.secret {
        req = req.header("X-Pointd-Signature", signature(secret, d.body.as_bytes()));
    }
    match req.send().await {
        Ok(r) if r.status().is_success() => Attempt {
            status: Some(r.status().as_u16()),
            error: None,
            next_ms: None,
        },
        Ok(r) => failed(
            Some(r.status().as_u16()),
            format!("the receiver answered {}", r.status()),
        ),
        Err(e) => failed(None, describe(&e)),
    }
}

/// A transport error with its causes (reqwest's own message hides the resolver's refusal).
fn describe(e: &reqwest::Error) -> String {
    let mut msg = if e.is_timeout() {
        "timed out".to_string()
    } else {
        e.to_string()
    };
    let mut src = std::error::Error::source(e);
    while let Some(s) = src {
        msg = format!("{msg}: {s}");
        src = s.source();
    }
    msg
}

/// The sender: delivers due outbox rows until `shutdown` flips, a few at a time, off the request
/// path. Wakes on job changes (a new terminal state may have queued one) and when the next retry
/// is due. A delivery interrupted by a crash is simply due again after the restart, with the same id.
pub async fn run(store: Store, cfg: CallbackConfig, mut shutdown: watch::Receiver<bool>) {
    let http = match client(&cfg) {
        Ok(c) => c,
        Err(e) => {
            tracing::error!(error = %e, "cannot build the webhook client; callbacks stay queued");
            return;
        }
    };
    let mut changes = store.events.subscribe();
    loop {
        let now = callbacks::now_ms();
        let due = match callbacks::due(&store.db, now, 16).await {
            Ok(d) => d,
            Err(e) => {
                tracing::warn!(error = %e, "reading the webhook outbox failed; retrying");
                Vec::new()
            }
        };
        let busy = !due.is_empty();
        let results =
            futures_util::future::join_all(due.iter().map(|d| attempt(&http, &cfg, d))).await;
        for (d, a) in due.iter().zip(results) {
            if let Some(err) = &a.error {
                tracing::info!(job = %d.job_id, delivery = %d.id, error = %err, "webhook attempt failed");
            }
            if let Err(e) = store.critical(|| callbacks::record(&store.db, d, &a)).await {
                tracing::warn!(job = %d.job_id, error = %e, "recording a webhook attempt failed");
                // The row is still due: pause rather than spin on a failing database.
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
        }
        if busy {
            continue;
        }
        let wait = match callbacks::next_due(&store.db).await {
            Ok(Some(t)) => Duration::from_millis(u64::try_from(t - now).unwrap_or(0).max(50)),
            _ => Duration::from_secs(5),
        }
        .min(Duration::from_secs(5));
        tokio::select! {
            _ = changes.changed() => {}
            _ = tokio::time::sleep(wait) => {}
            _ = shutdown.changed() => return,
        }
        if *shutdown.borrow() {
            return;
        }
    }
}
