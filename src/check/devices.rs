//! The hardware on the drone: `camera` (the V4L2 device gives a frame) and `serial` (the
//! autopilot's port opens).

use super::*;

/// The `/dev` nodes whose names start with one of `prefixes`, sorted, or "none": what is present
/// now, for the reason of a missing device.
fn dev_nodes(prefixes: &[&str]) -> String {
    let mut v: Vec<String> = std::fs::read_dir("/dev")
        .map(|rd| {
            rd.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| prefixes.iter().any(|p| n.starts_with(p)))
                .map(|n| format!("/dev/{n}"))
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    if v.is_empty() {
        "none".into()
    } else {
        v.join(", ")
    }
}

/// `/dev/video*` present now.
pub(super) fn video_devices() -> String {
    dev_nodes(&["video"])
}

pub(super) fn check_camera(spec: &SourceSpec, req: &CaptureRequest) -> Line {
    match spec {
        SourceSpec::Y4mStdin => {
            Line::new("camera", Status::Skip, "source is Y4M on stdin (y4m:-, the simulator): no camera to open")
        }
        SourceSpec::Y4mFile(p) => match crate::source::open_recording(p, None) {
            Ok(src) => {
                Line::new("camera", Status::Pass, format!("source is a recording, not a camera: {}", src.describe()))
            }
            Err(e) => Line::new("camera", Status::Fail, format!("source y4m:{}: {e}", p.display())),
        },
        SourceSpec::V4l(dev) => {
            if !dev.exists() {
                return Line::new(
                    "camera",
                    Status::Fail,
                    format!(
                        "missing: {} does not exist: no camera connected? (video devices present: {})",
                        dev.display(),
                        video_devices()
                    ),
                );
            }
            let (dev, req) = (dev.clone(), *req);
            let limit = req.read_timeout + CAMERA_EXTRA;
            let r = within(limit, "camera", move || -> Result<String, String> {
                let t0 = Instant::now();
                let mut cam = V4lCamera::open(&dev, req).map_err(|e| e.to_string())?;
                let neg = cam.negotiated().ok_or("the driver reported no format")?;
                let fps = neg.fps.map_or("rate not reported".to_string(), |f| format!("{f:.1} fps"));
                let opened = format!(
                    "{}: {:?} {}x{} at {fps} (asked for {}x{} at {} fps)",
                    dev.display(),
                    neg.format,
                    neg.width,
                    neg.height,
                    req.width,
                    req.height,
                    req.fps
                );
                match cam.next_frame() {
                    Ok(Some(f)) => Ok(format!(
                        "{opened}; first frame {}x{} after {:.2} s",
                        f.width(),
                        f.height(),
                        t0.elapsed().as_secs_f64()
                    )),
                    Ok(None) => Err(format!("{opened}; but the stream ended before a frame")),
                    Err(e) => Err(format!("{opened}; but no frame: {e}")),
                }
            });
            match r {
                Ok(Ok(d)) => Line::new("camera", Status::Pass, d),
                Ok(Err(e)) => Line::new("camera", Status::Fail, e),
                Err(e) => Line::new("camera", Status::Fail, format!("{spec}: {e}")),
            }
        }
    }
}

/// `serial:PORT:BAUD` -> (PORT, BAUD); `None` for another kind of address.
pub fn parse_serial(address: &str) -> Option<Result<(String, u32), String>> {
    let rest = address.strip_prefix("serial:")?;
    Some(match rest.rsplit_once(':') {
        Some((port, baud)) if !port.is_empty() => baud
            .parse::<u32>()
            .map(|b| (port.to_string(), b))
            .map_err(|_| format!("bad baud rate {baud:?} in {address}")),
        _ => Err(format!("{address} is not serial:PORT:BAUD")),
    })
}

pub(super) fn serial_ports() -> String {
    // USB CDC (Pixhawk), USB-serial adapters, and the SoC UARTs (Exynos ttySAC, PL011 ttyAMA);
    // not the legacy PC ports ttyS*, which exist on every x86 machine.
    dev_nodes(&["ttyACM", "ttyUSB", "ttyAMA", "ttySAC"])
}

pub(super) fn check_serial(address: &str) -> Line {
    let (port, baud) = match parse_serial(address) {
        None => return Line::new("serial", Status::Skip, format!("the link is {address}, not a serial port")),
        Some(Err(e)) => return Line::new("serial", Status::Fail, e),
        Some(Ok(x)) => x,
    };
    if !Path::new(&port).exists() {
        return Line::new(
            "serial",
            Status::Fail,
            format!(
                "missing: {port} does not exist: autopilot not connected or not powered? (serial ports present: {})",
                serial_ports()
            ),
        );
    }
    let p = port.clone();
    let r = within(SERIAL_DEADLINE, "serial", move || {
        serialport::new(&p, baud).timeout(Duration::from_millis(100)).open().map(|_| ()).map_err(|e| e.to_string())
    });
    match r {
        Ok(Ok(())) => Line::new("serial", Status::Pass, format!("{port} opens at {baud} baud")),
        Ok(Err(e)) => Line::new(
            "serial",
            Status::Fail,
            format!("{port} exists but does not open: {e} (permission: is the user in group dialout?)"),
        ),
        Err(e) => Line::new("serial", Status::Fail, format!("{port}: {e}")),
    }
}
