//! MCAP logs of a run: `/particles` as `foxglove.PointCloud`, `/diagnostics`
//! as JSON, and the metadata records `scene` and `partiflow`.
//!
//! The log is written append-only (no seeking back), one chunk per frame,
//! flushed as soon as the frame is complete: a reader following the file or
//! the byte stream sees each frame when it is made, the bytes already
//! written never change, and a log whose writer died is readable up to its
//! last complete frame. [`McapLog::finish`] adds the summary and index.
mod read;

pub use read::{read_log, DecodedFrame, DecodedGrid, LogContents};

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::io::{self, Write};

use mcap::records::{MessageHeader, Metadata};
use mcap::write::{NoSeek, WriteOptions};
use prost::Message as _;

use crate::proto::foxglove;
use crate::scene::{Compression, Precision};
use crate::solvers::{Diagnostics, Frame, GridField, Value};

/// Topic of the particle frames.
pub const PARTICLES_TOPIC: &str = "/particles";
/// Topic of the per-frame diagnostics.
pub const DIAGNOSTICS_TOPIC: &str = "/diagnostics";
/// Prefix of the mesh-field topics (`/grid/phi`).
pub const GRID_TOPIC_PREFIX: &str = "/grid/";

/// Errors while writing a log.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// The MCAP writer failed.
    #[error("writing MCAP: {0}")]
    Mcap(#[from] mcap::McapError),
    /// The sink failed.
    #[error("writing MCAP: {0}")]
    Io(#[from] io::Error),
}

impl From<OutputError> for io::Error {
    fn from(e: OutputError) -> io::Error {
        match e {
            OutputError::Io(e) => e,
            other => io::Error::other(other),
        }
    }
}

/// A writer that counts the bytes written and reports the count each time
/// it is flushed: everything before that count is final.
pub struct Committing<W: Write> {
    inner: W,
    written: u64,
    on_commit: Box<dyn FnMut(u64) + Send>,
}

impl<W: Write> Write for Committing<W> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.written += n as u64;
        Ok(n)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()?;
        (self.on_commit)(self.written);
        Ok(())
    }
}

/// What goes into a log besides the frames.
#[derive(Debug, Clone)]
pub struct LogInfo<'a> {
    /// Scene name.
    pub name: &'a str,
    /// Solver family.
    pub solver: &'a str,
    /// The scene's text.
    pub scene_toml: &'a str,
    /// Number type of particle fields.
    pub precision: Precision,
    /// Chunk compression.
    pub compression: Compression,
}

/// An MCAP log being written.
pub struct McapLog<W: Write> {
    writer: mcap::Writer<NoSeek<Committing<W>>>,
    particles: u16,
    diagnostics: u16,
    grid_schema: u16,
    /// `/grid/<name>` channels, added when a frame first carries the grid.
    grids: Vec<(String, u16)>,
    precision: Precision,
    sequence: u32,
    buf: Vec<u8>,
}

/// JSON schema of a `/diagnostics` message.
const DIAGNOSTICS_SCHEMA: &str = r#"{"title":"partiflow diagnostics","type":"object","properties":{"t":{"type":"number","description":"simulated time"},"step":{"type":"integer"},"dt":{"type":"number","description":"last time step"},"n_particles":{"type":"integer"},"wall_s":{"type":"number","description":"wall-clock seconds since the run started"}},"additionalProperties":{"type":["number","integer","string","null"]}}"#;

impl<W: Write> McapLog<W> {
    /// Starts a log on `sink`. `on_commit(n)` is called whenever the first
    /// `n` bytes are final (after the header and after every frame).
    pub fn create(
        sink: W,
        info: &LogInfo<'_>,
        on_commit: Box<dyn FnMut(u64) + Send>,
    ) -> Result<Self, OutputError> {
        let compression = match info.compression {
            Compression::None => None,
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::Zstd => Some(mcap::Compression::Zstd),
        };
        let sink = NoSeek::new(Committing {
            inner: sink,
            written: 0,
            on_commit,
        });
        let mut writer = WriteOptions::new()
            .compression(compression)
            .chunk_size(None)
            .disable_seeking(true)
            .library(format!("partiflow {}", crate::VERSION))
            .create(sink)?;
        let scene_meta = BTreeMap::from([
            ("name".to_string(), info.name.to_string()),
            ("solver".to_string(), info.solver.to_string()),
            ("toml".to_string(), info.scene_toml.to_string()),
        ]);
        writer.write_metadata(&Metadata {
            name: "scene".into(),
            metadata: scene_meta,
        })?;
        writer.write_metadata(&Metadata {
            name: "partiflow".into(),
            metadata: BTreeMap::from([
                ("version".to_string(), crate::VERSION.to_string()),
                ("build".to_string(), env!("PARTIFLOW_BUILD").to_string()),
            ]),
        })?;
        let pc = writer.add_schema(
            "foxglove.PointCloud",
            "protobuf",
            crate::proto::POINT_CLOUD_SCHEMA,
        )?;
        let particles = writer.add_channel(pc, PARTICLES_TOPIC, "protobuf", &BTreeMap::new())?;
        let ds = writer.add_schema(
            "partiflow.Diagnostics",
            "jsonschema",
            DIAGNOSTICS_SCHEMA.as_bytes(),
        )?;
        let diagnostics = writer.add_channel(ds, DIAGNOSTICS_TOPIC, "json", &BTreeMap::new())?;
        let grid_schema =
            writer.add_schema("foxglove.Grid", "protobuf", crate::proto::GRID_SCHEMA)?;
        writer.flush()?;
        Ok(McapLog {
            writer,
            particles,
            diagnostics,
            grid_schema,
            grids: Vec::new(),
            precision: info.precision,
            sequence: 0,
            buf: Vec::new(),
        })
    }

    /// Writes one frame and its diagnostics as one chunk, and flushes it.
    pub fn write_frame(
        &mut self,
        frame: &Frame,
        diagnostics: &Diagnostics,
    ) -> Result<(), OutputError> {
        let log_time = (frame.t.max(0.0) * 1e9).round() as u64;
        self.buf.clear();
        point_cloud(frame, self.precision)
            .encode(&mut self.buf)
            .map_err(io::Error::other)?;
        self.sequence += 1;
        self.writer.write_to_known_channel(
            &MessageHeader {
                channel_id: self.particles,
                sequence: self.sequence,
                log_time,
                publish_time: log_time,
            },
            &self.buf,
        )?;
        for grid in &frame.grids {
            let channel = match self.grids.iter().find(|(n, _)| *n == grid.name) {
                Some((_, id)) => *id,
                None => {
                    let topic = format!("{GRID_TOPIC_PREFIX}{}", grid.name);
                    let id = self.writer.add_channel(
                        self.grid_schema,
                        &topic,
                        "protobuf",
                        &BTreeMap::new(),
                    )?;
                    self.grids.push((grid.name.clone(), id));
                    id
                }
            };
            self.buf.clear();
            grid_message(frame.t, grid, self.precision)
                .encode(&mut self.buf)
                .map_err(io::Error::other)?;
            self.writer.write_to_known_channel(
                &MessageHeader {
                    channel_id: channel,
                    sequence: self.sequence,
                    log_time,
                    publish_time: log_time,
                },
                &self.buf,
            )?;
        }
        let json = diagnostics_json(diagnostics);
        self.writer.write_to_known_channel(
            &MessageHeader {
                channel_id: self.diagnostics,
                sequence: self.sequence,
                log_time,
                publish_time: log_time,
            },
            json.as_bytes(),
        )?;
        self.writer.flush()?;
        Ok(())
    }

    /// Writes the summary, index and footer, and flushes. The log is then a
    /// complete, indexed MCAP file.
    pub fn finish(mut self) -> Result<W, OutputError> {
        self.writer.finish()?;
        let mut inner = self.writer.into_inner().into_inner();
        inner.flush()?;
        Ok(inner.inner)
    }
}

impl<W: Write> crate::solvers::driver::FrameSink for McapLog<W> {
    fn write_frame(&mut self, frame: &Frame, diagnostics: &Diagnostics) -> io::Result<()> {
        McapLog::write_frame(self, frame, diagnostics).map_err(Into::into)
    }
}

/// Diagnostics as one JSON object, in their order; non-finite numbers as `null`.
pub fn diagnostics_json(d: &Diagnostics) -> String {
    let mut map = serde_json::Map::new();
    for (name, value) in &d.0 {
        let v = match value {
            Value::Number(x) => serde_json::Number::from_f64(*x)
                .map(serde_json::Value::Number)
                .unwrap_or(serde_json::Value::Null),
            Value::Count(n) => serde_json::Value::from(*n),
            Value::Text(s) => serde_json::Value::from(s.as_str()),
        };
        map.insert(name.clone(), v);
    }
    serde_json::Value::Object(map).to_string()
}

fn timestamp(t: f64) -> prost_types::Timestamp {
    let seconds = t.floor();
    prost_types::Timestamp {
        seconds: seconds as i64,
        nanos: ((t - seconds) * 1e9).round().min(999_999_999.0) as i32,
    }
}

fn identity_pose(position: [f64; 2]) -> foxglove::Pose {
    foxglove::Pose {
        position: Some(foxglove::Vector3 {
            x: position[0],
            y: position[1],
            z: 0.0,
        }),
        orientation: Some(foxglove::Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }),
    }
}

/// Packs a mesh field as a `foxglove.Grid` in the x-y plane: the pose is
/// the corner of cell (0, 0), rows run along x, one row per y.
pub fn grid_message(t: f64, g: &GridField, precision: Precision) -> foxglove::Grid {
    use foxglove::packed_element_field::NumericType;
    let (size, kind) = match precision {
        Precision::F32 => (4usize, NumericType::Float32),
        Precision::F64 => (8usize, NumericType::Float64),
    };
    let mut data = Vec::with_capacity(g.values.len() * size);
    for &v in &g.values {
        match precision {
            Precision::F32 => data.extend_from_slice(&(v as f32).to_le_bytes()),
            Precision::F64 => data.extend_from_slice(&v.to_le_bytes()),
        }
    }
    foxglove::Grid {
        timestamp: Some(timestamp(t)),
        frame_id: "world".into(),
        pose: Some(identity_pose([
            g.origin[0] - 0.5 * g.spacing[0],
            g.origin[1] - 0.5 * g.spacing[1],
        ])),
        column_count: g.nx as u32,
        cell_size: Some(foxglove::Vector2 {
            x: g.spacing[0],
            y: g.spacing[1],
        }),
        row_stride: (g.nx * size) as u32,
        cell_stride: size as u32,
        fields: vec![foxglove::PackedElementField {
            name: g.name.clone(),
            offset: 0,
            r#type: kind as i32,
        }],
        data,
    }
}

/// Packs a frame as a `foxglove.PointCloud`: `x`, `y`, `z` (0 beyond the
/// frame's dimension) then each field, little-endian, interleaved per point.
pub fn point_cloud(frame: &Frame, precision: Precision) -> foxglove::PointCloud {
    use foxglove::packed_element_field::NumericType;
    let (size, kind) = match precision {
        Precision::F32 => (4usize, NumericType::Float32),
        Precision::F64 => (8usize, NumericType::Float64),
    };
    let names: Vec<Cow<str>> = ["x", "y", "z"]
        .into_iter()
        .map(Cow::Borrowed)
        .chain(frame.fields.iter().map(|(n, _)| Cow::Borrowed(n.as_str())))
        .collect();
    let columns: Vec<Option<&[f64]>> = (0..3)
        .map(|d| frame.positions.get(d).map(Vec::as_slice))
        .chain(frame.fields.iter().map(|(_, v)| Some(v.as_slice())))
        .collect();
    let stride = size * names.len();
    let n = frame.len();
    let mut data = vec![0u8; n * stride];
    for (c, column) in columns.iter().enumerate() {
        let Some(column) = column else { continue };
        for (i, &value) in column.iter().enumerate() {
            let at = i * stride + c * size;
            match precision {
                Precision::F32 => data[at..at + 4].copy_from_slice(&(value as f32).to_le_bytes()),
                Precision::F64 => data[at..at + 8].copy_from_slice(&value.to_le_bytes()),
            }
        }
    }
    foxglove::PointCloud {
        timestamp: Some(timestamp(frame.t)),
        frame_id: "world".into(),
        pose: Some(identity_pose([0.0, 0.0])),
        point_stride: stride as u32,
        fields: names
            .iter()
            .enumerate()
            .map(|(c, name)| foxglove::PackedElementField {
                name: name.to_string(),
                offset: (c * size) as u32,
                r#type: kind as i32,
            })
            .collect(),
        data,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    fn frame(t: f64, n: usize) -> Frame {
        Frame {
            t,
            dim: 2,
            positions: vec![
                (0..n).map(|i| i as f64 * 0.5).collect(),
                (0..n).map(|i| -(i as f64)).collect(),
            ],
            fields: vec![("c".into(), (0..n).map(|i| (i % 2) as f64).collect())],
            grids: Vec::new(),
        }
    }

    fn info(precision: Precision) -> LogInfo<'static> {
        LogInfo {
            name: "test",
            solver: "advect2d",
            scene_toml: "name = \"test\"",
            precision,
            compression: Compression::Zstd,
        }
    }

    fn diag(t: f64) -> Diagnostics {
        let mut d = Diagnostics::default();
        d.num("t", t)
            .count("step", 3)
            .num("nan", f64::NAN)
            .text("note", "x");
        d
    }

    #[test]
    fn a_finished_log_holds_every_frame_and_the_metadata() {
        for precision in [Precision::F32, Precision::F64] {
            let commits = Arc::new(Mutex::new(Vec::new()));
            let c = commits.clone();
            let mut log = McapLog::create(
                Vec::new(),
                &info(precision),
                Box::new(move |n| c.lock().unwrap().push(n)),
            )
            .unwrap();
            for k in 0..3 {
                log.write_frame(&frame(k as f64 * 0.25, 5), &diag(k as f64))
                    .unwrap();
            }
            let bytes = log.finish().unwrap();
            let contents = read_log(&bytes).unwrap();
            assert!(contents.complete);
            assert_eq!(contents.frames.len(), 3);
            let f = &contents.frames[2];
            assert_eq!(f.t, 0.5);
            assert_eq!(f.field("x").unwrap()[3], 1.5);
            assert_eq!(f.field("y").unwrap()[4], -4.0);
            assert_eq!(f.field("z").unwrap(), &[0.0; 5]);
            assert_eq!(f.field("c").unwrap(), &[0.0, 1.0, 0.0, 1.0, 0.0]);
            assert_eq!(contents.diagnostics[1]["step"], 3);
            assert!(contents.diagnostics[1]["nan"].is_null());
            assert_eq!(contents.metadata["scene"]["toml"], "name = \"test\"");
            assert_eq!(contents.metadata["partiflow"]["version"], crate::VERSION);
            // Commits grow and the last one is the whole file.
            let commits = commits.lock().unwrap();
            assert!(commits.windows(2).all(|w| w[0] <= w[1]));
            assert_eq!(*commits.last().unwrap(), bytes.len() as u64);
            // The summary indexes every message (what seeking readers use).
            let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
            assert_eq!(summary.stats.unwrap().message_count, 6);
        }
    }

    #[test]
    fn mesh_fields_go_to_their_own_grid_channels() {
        let mut f = frame(0.5, 2);
        f.grids.push(GridField {
            name: "phi".into(),
            origin: [1.0, 2.0],
            spacing: [0.5, 0.25],
            nx: 3,
            ny: 2,
            values: vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0],
        });
        let mut log = McapLog::create(Vec::new(), &info(Precision::F32), Box::new(|_| {})).unwrap();
        log.write_frame(&f, &diag(0.5)).unwrap();
        log.write_frame(&f, &diag(0.5)).unwrap();
        let bytes = log.finish().unwrap();
        let contents = read_log(&bytes).unwrap();
        assert_eq!(contents.grids.len(), 2);
        let g = &contents.grids[1];
        assert_eq!((g.name.as_str(), g.nx, g.ny), ("phi", 3, 2));
        assert_eq!(g.corner, [0.75, 1.875]);
        assert_eq!(g.spacing, [0.5, 0.25]);
        assert_eq!(g.values[4], 4.0);
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        assert!(summary.channels.values().any(|c| c.topic == "/grid/phi"));
    }

    #[test]
    fn a_log_cut_at_any_commit_is_readable_up_to_its_last_frame() {
        let commits = Arc::new(Mutex::new(Vec::new()));
        let c = commits.clone();
        let mut log = McapLog::create(
            Vec::new(),
            &info(Precision::F32),
            Box::new(move |n| c.lock().unwrap().push(n)),
        )
        .unwrap();
        for k in 0..4 {
            log.write_frame(&frame(k as f64, 3), &diag(k as f64))
                .unwrap();
        }
        // The writer dies here: no summary, no footer.
        let bytes = log.writer.into_inner().into_inner().inner;
        let commits = commits.lock().unwrap().clone();
        for (k, &n) in commits.iter().enumerate() {
            let contents = read_log(&bytes[..n as usize]).unwrap();
            assert!(!contents.complete);
            assert_eq!(contents.frames.len(), k, "cut at commit {k}");
        }
        // A cut in the middle of a chunk loses only that frame.
        let mid = ((commits[2] + commits[3]) / 2) as usize;
        assert_eq!(read_log(&bytes[..mid]).unwrap().frames.len(), 2);
    }
}
