//! An observation off the wire, read against what the served model needs: the camera
//! image (any size, HWC or CHW, uint8 or float in [0, 1]), depth where the model observes
//! it, the robot's state, the task and an optional seed. Every refusal names the key.

use super::wire::{Dtype, NdArray, Wire};

/// Where the observation's parts are found in a request, and what the model needs.
#[derive(Debug, Clone)]
pub struct Expect {
    /// Key of the camera image (`a/b` looks inside nested maps); `None`: the one image
    /// the request holds.
    pub camera: Option<String>,
    /// Key of the depth image (read only when the model observes depth).
    pub depth: String,
    /// Key of the state vector; `None`: `state`, `observation/state` or `observation.state`.
    pub state: Option<String>,
    pub observes_rgb: bool,
    pub observes_depth: bool,
    pub proprio_dim: usize,
    pub tasks: Vec<String>,
}

/// The state keys tried when `--state-key` is not given.
pub const STATE_KEYS: [&str; 3] = ["state", "observation/state", "observation.state"];

/// One request's observation, ready for the model (resizing happens there).
#[derive(Debug, Clone, PartialEq)]
pub struct Request {
    /// `[H, W, 3]` sRGB bytes (empty when the model does not observe RGB).
    pub rgb: Vec<u8>,
    /// `(H, W)` of `rgb`.
    pub size: (usize, usize),
    /// Depth in metres `[H, W]` and its size, when the model observes depth.
    pub depth: Option<(Vec<f32>, (usize, usize))>,
    /// The robot's joint positions, in the model's proprio order.
    pub state: Vec<f32>,
    /// Index into the model's tasks.
    pub task: u32,
    /// The request's own noise seed, if it names one.
    pub seed: Option<u64>,
}

/// The value at `key` (`a/b` also looks inside nested maps).
pub fn lookup<'a>(msg: &'a Wire, key: &str) -> Option<&'a Wire> {
    let Wire::Map(map) = msg else { return None };
    if let Some(v) = map.get(key) {
        return Some(v);
    }
    let (head, rest) = key.split_once('/')?;
    lookup(map.get(head)?, rest)
}

/// Every array in `msg` with its key path.
fn arrays<'a>(msg: &'a Wire, at: &str, out: &mut Vec<(String, &'a NdArray)>) {
    match msg {
        Wire::Array(a) => out.push((at.to_string(), a)),
        Wire::Map(map) => {
            for (k, v) in map {
                let key = if at.is_empty() { k.clone() } else { format!("{at}/{k}") };
                arrays(v, &key, out);
            }
        }
        _ => {}
    }
}

/// `(H, W, channels-last)` of an image-shaped array: `[H, W, 3]` or `[3, H, W]`.
fn image_layout(a: &NdArray) -> Option<(usize, usize, bool)> {
    match a.shape.as_slice() {
        [h, w, 3] if *h > 3 || *w > 3 => Some((*h, *w, true)),
        [3, h, w] => Some((*h, *w, false)),
        [h, w, 3] => Some((*h, *w, true)),
        _ => None,
    }
}

fn is_image(a: &NdArray) -> bool {
    image_layout(a).is_some() && matches!(a.dtype, Dtype::U8 | Dtype::F32 | Dtype::F64)
}

/// The image at `key` as `[H, W, 3]` bytes.
fn rgb_bytes(key: &str, a: &NdArray) -> Result<(Vec<u8>, (usize, usize)), String> {
    let (h, w, last) = image_layout(a).ok_or_else(|| {
        format!("`{key}`: a camera image is [H, W, 3] or [3, H, W], this one has shape {:?}", a.shape)
    })?;
    if h == 0 || w == 0 {
        return Err(format!("`{key}`: the image is empty ({h}x{w})"));
    }
    let bytes: Vec<u8> = match a.dtype {
        Dtype::U8 => a.data.clone(),
        Dtype::F32 | Dtype::F64 => {
            let v = a.to_f64();
            if let Some(bad) = v.iter().find(|x| !(0.0..=1.0).contains(*x)) {
                return Err(format!("`{key}`: a float image holds values in [0, 1]; found {bad}"));
            }
            v.iter().map(|x| (x * 255.0).round() as u8).collect()
        }
        other => return Err(format!("`{key}`: a camera image is uint8 or float, not {}", other.name())),
    };
    if last {
        return Ok((bytes, (h, w)));
    }
    let mut hwc = vec![0u8; bytes.len()];
    for c in 0..3 {
        for i in 0..h * w {
            hwc[i * 3 + c] = bytes[c * h * w + i];
        }
    }
    Ok((hwc, (h, w)))
}

/// The depth image at `key` in metres: float metres or uint16 millimetres, `[H, W]`,
/// `[1, H, W]` or `[H, W, 1]`.
fn depth_metres(key: &str, a: &NdArray) -> Result<(Vec<f32>, (usize, usize)), String> {
    let (h, w) = match a.shape.as_slice() {
        [h, w] | [1, h, w] | [h, w, 1] => (*h, *w),
        other => return Err(format!("`{key}`: depth is [H, W] (or with a channel of 1), not {other:?}")),
    };
    if h == 0 || w == 0 {
        return Err(format!("`{key}`: the depth image is empty ({h}x{w})"));
    }
    let scale = match a.dtype {
        Dtype::F32 | Dtype::F64 => 1.0,
        Dtype::U16 => 1e-3,
        other => return Err(format!("`{key}`: depth is float metres or uint16 millimetres, not {}", other.name())),
    };
    let v = a.to_f64();
    if let Some(bad) = v.iter().find(|x| !x.is_finite() || **x < 0.0) {
        return Err(format!("`{key}`: depth must be finite and non-negative metres; found {bad}"));
    }
    Ok((v.iter().map(|x| (x * scale) as f32).collect(), (h, w)))
}

/// The task a request names: `task` (a name or an index) or `prompt` (a name; spaces read
/// as underscores); the model's only task when it names none.
fn task(msg: &Wire, tasks: &[String]) -> Result<u32, String> {
    let by_name = |key: &str, name: &str| {
        let norm = name.trim().replace(' ', "_");
        tasks
            .iter()
            .position(|t| *t == norm)
            .map(|i| i as u32)
            .ok_or_else(|| format!("`{key}`: `{name}` is not one of the model's tasks ({})", tasks.join(", ")))
    };
    match (lookup(msg, "task"), lookup(msg, "prompt")) {
        (Some(Wire::Str(s)), _) => by_name("task", s),
        (Some(Wire::Int(i)), _) => usize::try_from(*i)
            .ok()
            .filter(|i| *i < tasks.len())
            .map(|i| i as u32)
            .ok_or_else(|| format!("`task`: index {i} is not in 0..{}", tasks.len())),
        (Some(Wire::Array(a)), _) if a.elements() == 1 && matches!(a.dtype, Dtype::I32 | Dtype::I64) => {
            let i = a.to_f64()[0];
            if i >= 0.0 && (i as usize) < tasks.len() {
                Ok(i as u32)
            } else {
                Err(format!("`task`: index {i} is not in 0..{}", tasks.len()))
            }
        }
        (Some(other), _) => Err(format!("`task`: a task name or index, not {}", other.kind())),
        (None, Some(Wire::Str(s))) => by_name("prompt", s),
        (None, Some(other)) => Err(format!("`prompt`: a task name, not {}", other.kind())),
        (None, None) if tasks.len() == 1 => Ok(0),
        (None, None) => Err(format!(
            "missing key `task`: the model was trained on several tasks ({}); name one (or its index) in `task` or `prompt`",
            tasks.join(", ")
        )),
    }
}

fn state(msg: &Wire, expect: &Expect) -> Result<Vec<f32>, String> {
    let (key, value) = match &expect.state {
        Some(k) => (k.clone(), lookup(msg, k)),
        None => STATE_KEYS
            .iter()
            .find_map(|k| lookup(msg, k).map(|v| (k.to_string(), Some(v))))
            .unwrap_or_else(|| (STATE_KEYS[0].to_string(), None)),
    };
    let value = value.ok_or_else(|| {
        format!(
            "missing key `{key}`: the robot's {} joint positions (float32 [{}])",
            expect.proprio_dim, expect.proprio_dim
        )
    })?;
    let v: Vec<f64> = match value {
        Wire::Array(a) if matches!(a.dtype, Dtype::F32 | Dtype::F64 | Dtype::I32 | Dtype::I64) => {
            if a.shape.iter().filter(|d| **d != 1).count() > 1 {
                return Err(format!("`{key}`: the state is one vector, not shape {:?}", a.shape));
            }
            a.to_f64()
        }
        Wire::Array(a) => return Err(format!("`{key}`: the state is float, not {}", a.dtype.name())),
        Wire::List(items) => items
            .iter()
            .map(|x| match x {
                Wire::Float(f) => Ok(*f),
                Wire::Int(i) => Ok(*i as f64),
                other => Err(format!("`{key}`: a list of numbers, with {} in it", other.kind())),
            })
            .collect::<Result<_, _>>()?,
        other => return Err(format!("`{key}`: the state is a float array, not {}", other.kind())),
    };
    if v.len() != expect.proprio_dim {
        return Err(format!(
            "`{key}`: the model expects {} joint positions, the request has {}",
            expect.proprio_dim,
            v.len()
        ));
    }
    if let Some(bad) = v.iter().position(|x| !x.is_finite()) {
        return Err(format!("`{key}`: value {bad} is {} (joint positions must be finite)", v[bad]));
    }
    Ok(v.iter().map(|x| *x as f32).collect())
}

fn seed(msg: &Wire) -> Result<Option<u64>, String> {
    match lookup(msg, "seed") {
        None | Some(Wire::Nil) => Ok(None),
        Some(Wire::Int(i)) => u64::try_from(*i).map(Some).map_err(|_| format!("`seed`: {i} is negative")),
        Some(other) => Err(format!("`seed`: a non-negative integer, not {}", other.kind())),
    }
}

/// Reads one request's observation.
pub fn parse(msg: &Wire, expect: &Expect) -> Result<Request, String> {
    if !matches!(msg, Wire::Map(_)) {
        return Err(format!("a request is a map of observation keys, not {}", msg.kind()));
    }
    let (rgb, size) = if expect.observes_rgb {
        let (key, a) = match &expect.camera {
            Some(k) => match lookup(msg, k) {
                Some(Wire::Array(a)) => (k.clone(), a),
                Some(other) => return Err(format!("`{k}`: the camera image is an array, not {}", other.kind())),
                None => return Err(format!("missing key `{k}`: the camera image (uint8 [H, W, 3] or [3, H, W])")),
            },
            None => {
                let mut all = Vec::new();
                arrays(msg, "", &mut all);
                let images: Vec<_> = all.into_iter().filter(|(k, a)| *k != expect.depth && is_image(a)).collect();
                match images.as_slice() {
                    [(k, a)] => (k.clone(), *a),
                    [] => {
                        return Err(
                            "no camera image in the request (uint8 [H, W, 3] or [3, H, W], e.g. under `images/cam_high`)"
                                .into(),
                        );
                    }
                    many => {
                        return Err(format!(
                            "the request holds {} images ({}): start `modar serve` with --camera KEY to pick one",
                            many.len(),
                            many.iter().map(|(k, _)| format!("`{k}`")).collect::<Vec<_>>().join(", ")
                        ));
                    }
                }
            }
        };
        rgb_bytes(&key, a)?
    } else {
        (Vec::new(), (0, 0))
    };
    let depth = if expect.observes_depth {
        let key = &expect.depth;
        match lookup(msg, key) {
            Some(Wire::Array(a)) => Some(depth_metres(key, a)?),
            Some(other) => return Err(format!("`{key}`: depth is an array, not {}", other.kind())),
            None => return Err(format!("missing key `{key}`: the model observes depth (float32 metres, [H, W])")),
        }
    } else {
        None
    };
    Ok(Request { rgb, size, depth, state: state(msg, expect)?, task: task(msg, &expect.tasks)?, seed: seed(msg)? })
}

#[cfg(test)]
mod tests {
    use super::super::wire::map;
    use super::*;

    fn expect() -> Expect {
        Expect {
            camera: None,
            depth: "depth".into(),
            state: None,
            observes_rgb: true,
            observes_depth: true,
            proprio_dim: 3,
            tasks: vec!["lift".into(), "place_in_bin".into()],
        }
    }

    fn request(image: NdArray) -> Wire {
        map([
            ("images", map([("cam_high", Wire::Array(image))])),
            ("depth", Wire::Array(NdArray::f32(&[2, 2], &[0.5, 1.0, 1.5, 2.0]))),
            ("state", Wire::Array(NdArray::f32(&[3], &[0.1, 0.2, 0.3]))),
            ("prompt", Wire::Str("place in bin".into())),
        ])
    }

    /// Fuzzing the server's reader of outside bytes (see `modar_tests::fuzz`): msgpack
    /// messages as openpi-client packs them, mutated as bytes and as trees (a value
    /// swapped for another kind, a shape or dtype changed, a key renamed), through
    /// `decode` and `parse` as a connection's thread runs them; under the allocation bound
    /// of the unit tests' allocator. `MODAR_FUZZ_SECONDS` (default 1 s).
    #[test]
    fn fuzz_serve_requests() {
        use modar_tests::fuzz::{budget, mutate, run};
        let seeds: Vec<Wire> = vec![
            request(NdArray::u8(&[2, 2, 3], &[7; 12])),
            request(NdArray::f32(&[3, 2, 2], &[0.5; 12])),
            map([
                ("observation", map([("state", Wire::Array(NdArray::f32(&[3], &[0.0; 3])))])),
                ("image", Wire::Array(NdArray::u8(&[1, 1, 3], &[1, 2, 3]))),
                ("depth", Wire::Array(NdArray::f32(&[1, 1], &[1.0]))),
                ("seed", Wire::Int(3)),
            ]),
        ];
        let bytes: Vec<Vec<u8>> = seeds.iter().map(super::super::wire::encode).collect();
        let dict: [&[u8]; 10] = [
            b"\xc4",
            b"\xc5\xff\xff",
            b"\xc6\xff\xff\xff\xff",
            b"\xdd\xff\xff\xff\xff",
            b"\xdf\xff\xff\xff\xff",
            b"__ndarray__",
            b"shape",
            b"dtype",
            b"<f8",
            b"|b1",
        ];
        let e = expect();
        run(
            "serve-request",
            budget(1.0),
            6,
            |r| {
                let i = r.below(seeds.len());
                if r.chance(3) {
                    // a tree mutation, packed again
                    let Wire::Map(mut m) = seeds[i].clone() else { unreachable!() };
                    let keys: Vec<String> = m.keys().cloned().collect();
                    let k = &keys[r.below(keys.len())];
                    let v = match r.below(5) {
                        0 => Wire::Nil,
                        1 => Wire::Int(r.next_u64() as i64),
                        2 => Wire::Array(NdArray::u8(&[r.below(5), r.below(5), r.below(5)], &[0; 4])),
                        3 => Wire::Array(NdArray::f32(&[r.below(3)], &[f32::NAN; 2])),
                        _ => Wire::List(vec![Wire::Str(k.clone()); r.below(4)]),
                    };
                    m.insert(k.clone(), v);
                    super::super::wire::encode(&Wire::Map(m))
                } else {
                    mutate(r, &bytes[i], &dict, &bytes[(i + 1) % bytes.len()])
                }
            },
            |b| {
                if let Ok(msg) = super::super::wire::decode(b) {
                    let _ = parse(&msg, &e);
                }
            },
        );
    }

    #[test]
    fn chw_and_hwc_images_read_the_same_pixels() {
        // 2x2 image: pixel (y, x) has channels (10y + x, 100 + ..., 200 + ...)
        let hwc: Vec<u8> = (0..4).flat_map(|i| [i as u8, 100 + i as u8, 200 + i as u8]).collect();
        let chw: Vec<u8> = (0..3).flat_map(|c| (0..4).map(move |i| (100 * c + i) as u8)).collect();
        let a = parse(&request(NdArray::u8(&[2, 2, 3], &hwc)), &expect()).unwrap();
        let b = parse(&request(NdArray::u8(&[3, 2, 2], &chw)), &expect()).unwrap();
        assert_eq!(a.rgb, hwc);
        assert_eq!(a, b);
        assert_eq!(a.size, (2, 2));
        assert_eq!(a.task, 1, "the prompt `place in bin` names place_in_bin");
        assert_eq!(a.state, vec![0.1, 0.2, 0.3]);
        assert_eq!(a.depth.as_ref().unwrap().0, vec![0.5, 1.0, 1.5, 2.0]);
        let float: Vec<f32> = hwc.iter().map(|v| *v as f32 / 255.0).collect();
        let c = parse(&request(NdArray::f32(&[2, 2, 3], &float)), &expect()).unwrap();
        assert_eq!(c.rgb, hwc, "float images in [0, 1] read as the same bytes");
    }

    #[test]
    fn each_refusal_names_its_key() {
        let img = NdArray::u8(&[2, 2, 3], &[0; 12]);
        let e = expect();
        let with = |key: &str, v: Wire| {
            let Wire::Map(mut m) = request(img.clone()) else { unreachable!() };
            m.insert(key.to_string(), v);
            Wire::Map(m)
        };
        let without = |key: &str| {
            let Wire::Map(mut m) = request(img.clone()) else { unreachable!() };
            m.remove(key);
            Wire::Map(m)
        };
        let err = |w: Wire| parse(&w, &e).unwrap_err();
        assert!(err(without("state")).contains("missing key `state`"));
        assert!(err(without("depth")).contains("missing key `depth`"));
        assert!(err(with("state", Wire::Array(NdArray::f32(&[2], &[0.0, 1.0])))).contains("expects 3 joint positions"));
        assert!(
            err(with("state", Wire::Array(NdArray::f32(&[3], &[0.0, f32::NAN, 1.0]))))
                .contains("`state`: value 1 is NaN")
        );
        assert!(err(with("state", Wire::Array(NdArray::u8(&[3], &[0, 1, 2])))).contains("not uint8"));
        assert!(err(with("prompt", Wire::Str("stack".into()))).contains("`stack` is not one of the model's tasks"));
        assert!(err(with("task", Wire::Int(5))).contains("index 5 is not in 0..2"));
        assert!(
            err(with("depth", Wire::Array(NdArray::f32(&[2, 2], &[0.0, f32::INFINITY, 0.0, 0.0])))).contains("`depth`")
        );
        assert!(err(with("seed", Wire::Int(-1))).contains("`seed`"));
        assert!(err(without("images")).contains("no camera image"));
        let two = with("wrist", Wire::Array(NdArray::u8(&[4, 4, 3], &[0; 48])));
        assert!(err(two).contains("--camera KEY"));
        let bad = NdArray::f32(&[2, 2, 3], &[2.0; 12]);
        assert!(err(request(bad)).contains("`images/cam_high`: a float image holds values in [0, 1]"));
        let named = Expect { camera: Some("images/cam_low".into()), ..expect() };
        assert!(parse(&request(img.clone()), &named).unwrap_err().contains("missing key `images/cam_low`"));
        assert!(parse(&Wire::Int(3), &e).unwrap_err().contains("a map"));
        // the state under openpi's and LeRobot's other names, and a task by index
        let Wire::Map(mut m) = without("state") else { unreachable!() };
        m.insert("observation.state".into(), Wire::List(vec![Wire::Int(1), Wire::Float(2.0), Wire::Int(3)]));
        m.insert("task".into(), Wire::Int(0));
        let ok = parse(&Wire::Map(m), &e).unwrap();
        assert_eq!((ok.state, ok.task), (vec![1.0, 2.0, 3.0], 0));
    }
}
