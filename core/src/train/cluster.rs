//! Training across machines: the rendezvous of `nodes` processes and the gradient average
//! between them on the CPU.
//!
//! The launch follows torchrun's: every machine runs the same `modar train` command with
//! its own node rank; node 0 is the rendezvous host. The others find it through an
//! endpoint, either its address (`tcp://HOST:PORT`, node 0 listens there) or a file on a
//! filesystem every node mounts (`file:PATH`, node 0 listens on a free port and writes its
//! address into the file). Each joining node says who it is (node rank, node count, the
//! program's version); node 0 waits until every rank has joined, refusing duplicates and
//! mismatches with a reason the refused node prints, and then releases them all at once.
//!
//! What travels over the rendezvous afterwards is small and one-off on GPU machines (node
//! 0's checkpoint so every node starts from the same state, then NCCL's unique id: NCCL
//! carries the gradients between the GPUs of all nodes, see `parallel::nccl`). On the CPU,
//! [`Cluster`] is also the gradient reduction: each node sends its flat gradients to node
//! 0, which sums them in node order and sends the same mean back to every node, so all
//! nodes take bit-identical optimizer steps. It is what makes multi-node training testable
//! without GPUs (processes on one machine, or CPU machines); GPUs use NCCL.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream, ToSocketAddrs};
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};

use super::parallel::{GradReduce, flatten, unflatten};
use crate::error::{ModarError, Result};

/// The first line a joining node sends.
const HELLO: &str = "modar-node/1";
/// The largest message accepted (a checkpoint of the paper preset with its optimizer state
/// is a few GB at most).
const MAX_MESSAGE: u64 = 64 << 30;

/// Where the nodes meet.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Endpoint {
    /// `tcp://HOST:PORT`: node 0 listens on this address, the others connect to it.
    Tcp(String),
    /// `file:PATH`: node 0 writes its address into this file, the others read it.
    File(PathBuf),
}

impl FromStr for Endpoint {
    type Err = ModarError;
    fn from_str(s: &str) -> Result<Self> {
        let bad = |reason: &str| ModarError::Cluster { endpoint: s.to_string(), reason: reason.to_string() };
        if let Some(addr) = s.strip_prefix("tcp://") {
            let (host, port) = addr.rsplit_once(':').ok_or_else(|| bad("expected tcp://HOST:PORT"))?;
            if host.is_empty() || port.parse::<u16>().is_err() {
                return Err(bad("expected tcp://HOST:PORT with a port of 0-65535"));
            }
            Ok(Self::Tcp(addr.to_string()))
        } else if let Some(path) = s.strip_prefix("file://").or_else(|| s.strip_prefix("file:")) {
            if path.is_empty() {
                return Err(bad("expected file:PATH"));
            }
            Ok(Self::File(PathBuf::from(path)))
        } else {
            Err(bad("expected tcp://HOST:PORT (node 0's address) or file:PATH (a file every node can read)"))
        }
    }
}

impl std::fmt::Display for Endpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Tcp(a) => write!(f, "tcp://{a}"),
            Self::File(p) => write!(f, "file:{}", p.display()),
        }
    }
}

/// One process's place in a multi-node run.
#[derive(Debug, Clone)]
pub struct NodeSpec {
    pub nodes: usize,
    pub node_rank: usize,
    pub endpoint: Endpoint,
    /// How long node 0 waits for the others to join, and they for it.
    pub join_timeout: Duration,
}

impl NodeSpec {
    pub fn new(nodes: usize, node_rank: usize, endpoint: Endpoint) -> Result<Self> {
        if nodes < 2 || node_rank >= nodes {
            return Err(ModarError::Cluster {
                endpoint: endpoint.to_string(),
                reason: format!(
                    "node rank {node_rank} of {nodes} nodes: need at least 2 nodes and a rank below their count"
                ),
            });
        }
        Ok(Self { nodes, node_rank, endpoint, join_timeout: Duration::from_secs(600) })
    }

    fn err(&self, reason: impl Into<String>) -> ModarError {
        ModarError::Cluster { endpoint: self.endpoint.to_string(), reason: reason.into() }
    }
}

/// The connections of a joined run: node 0 holds one per other node (in node order), the
/// others one to node 0.
#[derive(Debug)]
pub struct Cluster {
    spec: NodeSpec,
    links: Mutex<Vec<TcpStream>>,
}

/// What a joining node says about itself.
#[derive(Debug, serde::Serialize, serde::Deserialize)]
struct Hello {
    node_rank: usize,
    nodes: usize,
    version: String,
}

/// Node 0's answer to a hello.
#[derive(Debug, serde::Serialize, serde::Deserialize)]
struct Verdict {
    error: Option<String>,
}

/// One line, read a byte at a time: a buffered reader could swallow the bytes after it.
fn line_of(mut stream: &TcpStream) -> std::io::Result<String> {
    let mut line = Vec::new();
    let mut byte = [0u8; 1];
    while line.len() < 4096 {
        stream.read_exact(&mut byte)?;
        if byte[0] == b'\n' {
            break;
        }
        line.push(byte[0]);
    }
    Ok(String::from_utf8_lossy(&line).trim_end().to_string())
}

fn send_json(mut stream: &TcpStream, value: &impl serde::Serialize) -> std::io::Result<()> {
    let mut bytes = serde_json::to_vec(value).map_err(std::io::Error::other)?;
    bytes.push(b'\n');
    stream.write_all(&bytes)
}

/// The address node 0 advertises through a rendezvous file: `MODAR_NODE_ADDRESS` if set,
/// else this machine's host name.
fn advertised_host() -> String {
    if let Ok(a) = std::env::var("MODAR_NODE_ADDRESS")
        && !a.is_empty()
    {
        return a;
    }
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty() && (h.as_str(), 0u16).to_socket_addrs().is_ok())
        .unwrap_or_else(|| "127.0.0.1".to_string())
}

impl Cluster {
    /// Joins the run `spec` describes: node 0 waits for all others, the others for node 0.
    pub fn join(spec: NodeSpec) -> Result<Self> {
        let links = if spec.node_rank == 0 { Self::host(&spec)? } else { vec![Self::visit(&spec)?] };
        for l in &links {
            l.set_read_timeout(None).map_err(|e| spec.err(e.to_string()))?;
            let _ = l.set_nodelay(true);
        }
        Ok(Self { spec, links: Mutex::new(links) })
    }

    pub fn spec(&self) -> &NodeSpec {
        &self.spec
    }

    fn host(spec: &NodeSpec) -> Result<Vec<TcpStream>> {
        let (listener, published) = match &spec.endpoint {
            Endpoint::Tcp(addr) => {
                (TcpListener::bind(addr).map_err(|e| spec.err(format!("node 0 cannot listen there: {e}")))?, None)
            }
            Endpoint::File(path) => {
                let l = TcpListener::bind("0.0.0.0:0").map_err(|e| spec.err(format!("cannot listen: {e}")))?;
                let port = l.local_addr().map_err(|e| spec.err(e.to_string()))?.port();
                let addr = format!("{}:{port}\n", advertised_host());
                crate::checkpoint::write_atomic(path, addr.as_bytes())?;
                (l, Some(path.clone()))
            }
        };
        listener.set_nonblocking(true).map_err(|e| spec.err(e.to_string()))?;
        let deadline = Instant::now() + spec.join_timeout;
        let mut joined: Vec<Option<TcpStream>> = (0..spec.nodes).map(|_| None).collect();
        let version = env!("CARGO_PKG_VERSION");
        while joined.iter().skip(1).any(Option::is_none) {
            let (stream, from) = match listener.accept() {
                Ok(s) => s,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    if Instant::now() > deadline {
                        let missing: Vec<String> =
                            (1..spec.nodes).filter(|&r| joined[r].is_none()).map(|r| r.to_string()).collect();
                        return Err(spec.err(format!(
                            "node(s) {} did not join within {} s",
                            missing.join(", "),
                            spec.join_timeout.as_secs()
                        )));
                    }
                    std::thread::sleep(Duration::from_millis(20));
                    continue;
                }
                Err(e) => return Err(spec.err(format!("accepting a node: {e}"))),
            };
            // A stray or broken connection is dropped; the run waits for the real node.
            let refused = |stream: &TcpStream, reason: String| {
                eprintln!("rendezvous: refused {from}: {reason}");
                let _ = send_json(stream, &Verdict { error: Some(reason) });
            };
            if stream.set_nonblocking(false).is_err() || stream.set_read_timeout(Some(Duration::from_secs(10))).is_err()
            {
                continue;
            }
            let Ok(first) = line_of(&stream) else { continue };
            if first != HELLO {
                refused(&stream, format!("not a modar node (it said {first:?})"));
                continue;
            }
            let hello: Hello = match line_of(&stream).map(|l| serde_json::from_str(&l)) {
                Ok(Ok(h)) => h,
                _ => {
                    refused(&stream, "an unreadable hello".into());
                    continue;
                }
            };
            let reason = if hello.nodes != spec.nodes {
                Some(format!("it was started with --nodes {}, node 0 with --nodes {}", hello.nodes, spec.nodes))
            } else if hello.node_rank == 0 || hello.node_rank >= spec.nodes {
                Some(format!("node rank {} is not one of 1..{}", hello.node_rank, spec.nodes - 1))
            } else if joined[hello.node_rank].is_some() {
                Some(format!("node rank {} has joined already", hello.node_rank))
            } else if hello.version != version {
                Some(format!("it runs modar {}, node 0 runs {version}", hello.version))
            } else {
                None
            };
            match reason {
                Some(r) => refused(&stream, r),
                None => joined[hello.node_rank] = Some(stream),
            }
        }
        // Everyone is in: release them together.
        let links: Vec<TcpStream> = joined.into_iter().skip(1).flatten().collect();
        for (i, l) in links.iter().enumerate() {
            send_json(l, &Verdict { error: None }).map_err(|e| spec.err(format!("node {} left: {e}", i + 1)))?;
        }
        if let Some(path) = published {
            // A later run must not find this run's address.
            let _ = std::fs::remove_file(path);
        }
        Ok(links)
    }

    /// Node 0's address: the endpoint's, or the one in the rendezvous file once it is there.
    fn address(path: &Path) -> Option<String> {
        let text = std::fs::read_to_string(path).ok()?;
        let a = text.trim();
        (!a.is_empty()).then(|| a.to_string())
    }

    fn visit(spec: &NodeSpec) -> Result<TcpStream> {
        let deadline = Instant::now() + spec.join_timeout;
        let mut last = String::from("nothing tried yet");
        loop {
            if Instant::now() > deadline {
                return Err(
                    spec.err(format!("node 0 did not answer within {} s (last: {last})", spec.join_timeout.as_secs()))
                );
            }
            let addr = match &spec.endpoint {
                Endpoint::Tcp(a) => Some(a.clone()),
                Endpoint::File(p) => Self::address(p),
            };
            let Some(addr) = addr else {
                last = "the rendezvous file is not there yet".into();
                std::thread::sleep(Duration::from_millis(100));
                continue;
            };
            // Node 0 may not be listening yet (or the file is a finished run's): retry.
            let stream = match addr
                .to_socket_addrs()
                .map_err(|e| e.to_string())
                .and_then(|mut a| a.next().ok_or_else(|| "no address".to_string()))
                .and_then(|a| TcpStream::connect_timeout(&a, Duration::from_secs(5)).map_err(|e| e.to_string()))
            {
                Ok(s) => s,
                Err(e) => {
                    last = format!("{addr}: {e}");
                    std::thread::sleep(Duration::from_millis(200));
                    continue;
                }
            };
            let hello =
                Hello { node_rank: spec.node_rank, nodes: spec.nodes, version: env!("CARGO_PKG_VERSION").to_string() };
            let sent = (|| -> std::io::Result<Verdict> {
                (&stream).write_all(format!("{HELLO}\n").as_bytes())?;
                send_json(&stream, &hello)?;
                // Node 0 answers once every node has joined.
                let left = deadline.saturating_duration_since(Instant::now()).max(Duration::from_secs(1));
                stream.set_read_timeout(Some(left))?;
                serde_json::from_str(&line_of(&stream)?).map_err(std::io::Error::other)
            })();
            match sent {
                Ok(Verdict { error: None }) => return Ok(stream),
                Ok(Verdict { error: Some(reason) }) => {
                    return Err(spec.err(format!("node 0 refused this node: {reason}")));
                }
                Err(e) => {
                    last = format!("{addr}: {e}");
                    std::thread::sleep(Duration::from_millis(200));
                }
            }
        }
    }

    fn lost(&self, peer: usize, e: std::io::Error) -> ModarError {
        let who = if self.spec.node_rank == 0 { format!("node {peer}") } else { "node 0".to_string() };
        self.spec.err(format!("{who} left the run ({e})"))
    }

    fn send(mut stream: &TcpStream, bytes: &[u8]) -> std::io::Result<()> {
        stream.write_all(&(bytes.len() as u64).to_le_bytes())?;
        stream.write_all(bytes)
    }

    fn receive(mut stream: &TcpStream) -> std::io::Result<Vec<u8>> {
        let mut len = [0u8; 8];
        stream.read_exact(&mut len)?;
        let n = u64::from_le_bytes(len);
        if n > MAX_MESSAGE {
            return Err(std::io::Error::other(format!("a message of {n} bytes")));
        }
        let mut buf = vec![0u8; n as usize];
        stream.read_exact(&mut buf)?;
        Ok(buf)
    }

    fn links(&self) -> Result<std::sync::MutexGuard<'_, Vec<TcpStream>>> {
        self.links.lock().map_err(|_| self.spec.err("a thread failed while using the node links"))
    }

    /// Node 0's `bytes` on every node (the others pass `None` and get node 0's).
    pub fn broadcast(&self, bytes: Option<&[u8]>) -> Result<Vec<u8>> {
        let links = self.links()?;
        if self.spec.node_rank == 0 {
            let bytes = bytes.ok_or_else(|| self.spec.err("node 0 has nothing to broadcast"))?;
            for (i, l) in links.iter().enumerate() {
                Self::send(l, bytes).map_err(|e| self.lost(i + 1, e))?;
            }
            Ok(bytes.to_vec())
        } else {
            Self::receive(&links[0]).map_err(|e| self.lost(0, e))
        }
    }

    /// The mean over nodes of every node's `values` (identical bytes on every node).
    pub fn mean_f32(&self, values: &[f32]) -> Result<Vec<f32>> {
        let links = self.links()?;
        let to_bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let from_bytes = |b: &[u8]| b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        if self.spec.node_rank == 0 {
            let mut sum = values.to_vec();
            for (i, l) in links.iter().enumerate() {
                let theirs: Vec<f32> = from_bytes(&Self::receive(l).map_err(|e| self.lost(i + 1, e))?);
                if theirs.len() != sum.len() {
                    return Err(self.spec.err(format!(
                        "node {} sent {} values, node 0 has {}: are all nodes training the same model?",
                        i + 1,
                        theirs.len(),
                        sum.len()
                    )));
                }
                for (a, b) in sum.iter_mut().zip(&theirs) {
                    *a += b;
                }
            }
            let k = self.spec.nodes as f32;
            let mean: Vec<f32> = sum.iter().map(|s| s / k).collect();
            let bytes = to_bytes(&mean);
            for (i, l) in links.iter().enumerate() {
                Self::send(l, &bytes).map_err(|e| self.lost(i + 1, e))?;
            }
            Ok(mean)
        } else {
            Self::send(&links[0], &to_bytes(values)).map_err(|e| self.lost(0, e))?;
            let mean: Vec<f32> = from_bytes(&Self::receive(&links[0]).map_err(|e| self.lost(0, e))?);
            if mean.len() != values.len() {
                return Err(self.spec.err("node 0 answered with another number of values"));
            }
            Ok(mean)
        }
    }
}

/// One rank per node: a node's own ranks (CPU ranks) have averaged their gradients first.
impl GradReduce for Cluster {
    fn world(&self) -> usize {
        self.spec.nodes
    }

    fn local(&self) -> usize {
        1
    }

    fn mean(&self, rank: usize, grads: Vec<Tensor>, scalars: &[f32]) -> Result<(Vec<Tensor>, Vec<f32>)> {
        if rank != 0 {
            return Err(self.spec.err(format!("a node has one rank in the reduction, not rank {rank}")));
        }
        let (flat, shapes) = flatten(&grads)?;
        let dev = flat.device().clone();
        let mut values = flat.to_device(&Device::Cpu)?.to_vec1::<f32>()?;
        let m = values.len();
        values.extend_from_slice(scalars);
        let mean = self.mean_f32(&values)?;
        let g = Tensor::from_slice(&mean[..m], m, &dev)?;
        Ok((unflatten(&g, &shapes)?, mean[m..].to_vec()))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn free_port() -> u16 {
        TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
    }

    /// A fresh folder under the temp dir, removed by the test that made it.
    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("modar-cluster-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn spec(nodes: usize, rank: usize, endpoint: &Endpoint) -> NodeSpec {
        let mut s = NodeSpec::new(nodes, rank, endpoint.clone()).unwrap();
        s.join_timeout = Duration::from_secs(20);
        s
    }

    #[test]
    fn endpoints_parse_and_bad_ones_say_what_is_expected() {
        assert_eq!("tcp://10.0.0.1:29500".parse::<Endpoint>().unwrap(), Endpoint::Tcp("10.0.0.1:29500".into()));
        assert_eq!("file:/shared/run.addr".parse::<Endpoint>().unwrap(), Endpoint::File("/shared/run.addr".into()));
        assert_eq!("file:///shared/x".parse::<Endpoint>().unwrap(), Endpoint::File("/shared/x".into()));
        for bad in ["10.0.0.1:29500", "tcp://host", "tcp://host:99999", "file:"] {
            let e = bad.parse::<Endpoint>().unwrap_err().to_string();
            assert!(e.contains(bad) && e.contains("expected"), "{e}");
        }
        assert!(NodeSpec::new(1, 0, Endpoint::Tcp("h:1".into())).is_err());
        assert!(NodeSpec::new(2, 2, Endpoint::Tcp("h:1".into())).is_err());
    }

    /// Three nodes meet through each kind of endpoint (the others start first), and every
    /// node gets the same mean and node 0's broadcast.
    #[test]
    fn nodes_meet_and_average_through_an_address_or_a_file() {
        let dir = scratch("meet");
        for endpoint in [Endpoint::Tcp(format!("127.0.0.1:{}", free_port())), Endpoint::File(dir.join("rendezvous"))] {
            let out: Vec<(Vec<f32>, Vec<u8>)> = std::thread::scope(|s| {
                let hs: Vec<_> = (0..3)
                    .rev()
                    .map(|rank| {
                        let spec = spec(3, rank, &endpoint);
                        s.spawn(move || {
                            if rank == 0 {
                                std::thread::sleep(Duration::from_millis(300));
                            }
                            let c = Cluster::join(spec).unwrap();
                            let mean = c.mean_f32(&[rank as f32, 10.0 * rank as f32 + 1.0]).unwrap();
                            let b = c.broadcast((rank == 0).then_some(b"from node 0".as_slice())).unwrap();
                            // A second round reads that round's values, not the first's.
                            let again = c.mean_f32(&[3.0 * rank as f32, 0.0]).unwrap();
                            assert_eq!(again, vec![3.0, 0.0]);
                            (mean, b)
                        })
                    })
                    .collect();
                hs.into_iter().map(|h| h.join().unwrap()).collect()
            });
            for (mean, b) in out {
                assert_eq!(mean, vec![1.0, 11.0]);
                assert_eq!(b, b"from node 0");
            }
            if let Endpoint::File(p) = &endpoint {
                assert!(!p.exists(), "node 0 removes the rendezvous file once everyone has joined");
            }
        }
        std::fs::remove_dir_all(dir).unwrap();
    }

    /// A node started with the wrong node count, or a rank that has joined already, is
    /// refused with the reason; the run still forms with the right nodes, and a node that
    /// goes away is named on node 0.
    #[test]
    fn mismatched_and_duplicate_nodes_are_refused_with_the_reason() {
        let endpoint = Endpoint::Tcp(format!("127.0.0.1:{}", free_port()));
        std::thread::scope(|s| {
            let host = s.spawn(|| Cluster::join(spec(3, 0, &endpoint)).unwrap());
            let e = Cluster::join(spec(4, 1, &endpoint)).unwrap_err().to_string();
            assert!(e.contains("--nodes 4") && e.contains("--nodes 3"), "{e}");
            // Node 1 waits for the release; a second node 1 arriving meanwhile is refused.
            let one = s.spawn(|| Cluster::join(spec(3, 1, &endpoint)).unwrap());
            std::thread::sleep(Duration::from_millis(500));
            let e = Cluster::join(spec(3, 1, &endpoint)).unwrap_err().to_string();
            assert!(e.contains("node rank 1 has joined already"), "{e}");
            let two = Cluster::join(spec(3, 2, &endpoint)).unwrap();
            let (host, one) = (host.join().unwrap(), one.join().unwrap());
            std::thread::scope(|s2| {
                let h = s2.spawn(|| host.mean_f32(&[4.0]).unwrap());
                let o = s2.spawn(|| one.mean_f32(&[2.0]).unwrap());
                assert_eq!(two.mean_f32(&[0.0]).unwrap(), vec![2.0]);
                assert_eq!(h.join().unwrap(), vec![2.0]);
                assert_eq!(o.join().unwrap(), vec![2.0]);
            });
            drop(two);
            let o = s.spawn(move || one.mean_f32(&[1.0]));
            let e = host.mean_f32(&[1.0]).unwrap_err().to_string();
            assert!(e.contains("node 2 left the run"), "{e}");
            // Node 1 then loses node 0 (dropped with the scope's end of `host`).
            drop(host);
            let e = o.join().unwrap().unwrap_err().to_string();
            assert!(e.contains("node 0 left the run"), "{e}");
        });
    }

    #[test]
    fn a_missing_node_0_times_out_with_the_endpoint_named() {
        let dir = scratch("missing");
        let endpoint = Endpoint::File(dir.join("never"));
        let mut s = spec(2, 1, &endpoint);
        s.join_timeout = Duration::from_millis(500);
        let e = Cluster::join(s).unwrap_err().to_string();
        assert!(e.contains("never") && e.contains("did not answer") && e.contains("not there yet"), "{e}");
        std::fs::remove_dir_all(dir).unwrap();
    }
}
