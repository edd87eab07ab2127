//! Reading partiflow's MCAP logs back: frames as arrays, diagnostics as JSON.
//! Works on finished logs and on logs cut anywhere (live or crashed): it
//! reads records in file order and stops cleanly at a truncated end.
use std::collections::BTreeMap;

use mcap::records::Record;
use prost::Message as _;

use super::{DIAGNOSTICS_TOPIC, GRID_TOPIC_PREFIX, PARTICLES_TOPIC};
use crate::proto::foxglove;

/// One `/particles` message, decoded.
#[derive(Debug, Clone)]
pub struct DecodedFrame {
    /// Simulated time (from the log time).
    pub t: f64,
    /// Every packed field, `x`, `y`, `z` first, as f64.
    pub fields: Vec<(String, Vec<f64>)>,
}

impl DecodedFrame {
    /// A field by name.
    pub fn field(&self, name: &str) -> Option<&[f64]> {
        self.fields
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_slice())
    }
}

/// One `/grid/<name>` message, decoded.
#[derive(Debug, Clone)]
pub struct DecodedGrid {
    /// Simulated time.
    pub t: f64,
    /// Field name.
    pub name: String,
    /// Corner of cell (0, 0).
    pub corner: [f64; 2],
    /// Cell size.
    pub spacing: [f64; 2],
    /// Cells along x.
    pub nx: usize,
    /// Cells along y.
    pub ny: usize,
    /// Values, x fastest.
    pub values: Vec<f64>,
}

/// What a log holds.
#[derive(Debug, Clone, Default)]
pub struct LogContents {
    /// `/particles` frames in file order.
    pub frames: Vec<DecodedFrame>,
    /// `/diagnostics` messages in file order.
    pub diagnostics: Vec<serde_json::Value>,
    /// `/grid/<name>` messages in file order.
    pub grids: Vec<DecodedGrid>,
    /// Metadata records by name.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// True when the log ends with its footer (it was finished).
    pub complete: bool,
}

/// Errors reading a log.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// Not an MCAP file, or corrupt before its end.
    #[error("reading MCAP: {0}")]
    Mcap(#[from] mcap::McapError),
    /// A `/particles` message that is not a valid point cloud.
    #[error("decoding {PARTICLES_TOPIC} message: {0}")]
    Decode(String),
}

/// Reads a finished or truncated log.
pub fn read_log(bytes: &[u8]) -> Result<LogContents, ReadError> {
    let mut out = LogContents::default();
    let mut topics: BTreeMap<u16, String> = BTreeMap::new();
    let mut reader = mcap::sans_io::linear_reader::LinearReader::new();
    let mut fed = 0usize;
    // Feed everything; a truncated tail ends the loop without an error.
    loop {
        let Some(event) = reader.next_event() else {
            break;
        };
        match event {
            Ok(mcap::sans_io::linear_reader::LinearReadEvent::ReadRequest(n)) => {
                if fed >= bytes.len() {
                    break;
                }
                let take = n.min(bytes.len() - fed);
                reader.insert(take).copy_from_slice(&bytes[fed..fed + take]);
                reader.notify_read(take);
                fed += take;
            }
            Ok(mcap::sans_io::linear_reader::LinearReadEvent::Record { opcode, data }) => {
                let record = mcap::parse_record(opcode, data)?;
                match record {
                    Record::Channel(c) => {
                        topics.insert(c.id, c.topic.to_string());
                    }
                    Record::Message { header, data } => {
                        let topic = topics.get(&header.channel_id).map(String::as_str);
                        let t = header.log_time as f64 * 1e-9;
                        match topic {
                            Some(PARTICLES_TOPIC) => out.frames.push(decode_point_cloud(t, &data)?),
                            Some(topic) if topic.starts_with(GRID_TOPIC_PREFIX) => {
                                out.grids.push(decode_grid(t, &data)?)
                            }
                            Some(DIAGNOSTICS_TOPIC) => out.diagnostics.push(
                                serde_json::from_slice(&data)
                                    .map_err(|e| ReadError::Decode(e.to_string()))?,
                            ),
                            _ => {}
                        }
                    }
                    Record::Metadata(m) => {
                        out.metadata.insert(m.name.clone(), m.metadata.clone());
                    }
                    Record::Footer(_) => out.complete = true,
                    _ => {}
                }
            }
            Err(e) => {
                // An error after the data ran out is the truncated tail.
                if fed >= bytes.len() {
                    break;
                }
                return Err(e.into());
            }
        }
    }
    Ok(out)
}

fn decode_point_cloud(t: f64, data: &[u8]) -> Result<DecodedFrame, ReadError> {
    use foxglove::packed_element_field::NumericType;
    let pc = foxglove::PointCloud::decode(data).map_err(|e| ReadError::Decode(e.to_string()))?;
    let stride = pc.point_stride as usize;
    if stride == 0 || pc.data.len() % stride != 0 {
        return Err(ReadError::Decode(format!(
            "data of {} bytes is not a multiple of the stride {stride}",
            pc.data.len()
        )));
    }
    let n = pc.data.len() / stride;
    let mut fields = Vec::with_capacity(pc.fields.len());
    for f in &pc.fields {
        let off = f.offset as usize;
        let values = match NumericType::try_from(f.r#type) {
            Ok(NumericType::Float32) if off + 4 <= stride => (0..n)
                .map(|i| {
                    let at = i * stride + off;
                    f32::from_le_bytes(pc.data[at..at + 4].try_into().expect("4 bytes")) as f64
                })
                .collect(),
            Ok(NumericType::Float64) if off + 8 <= stride => (0..n)
                .map(|i| {
                    let at = i * stride + off;
                    f64::from_le_bytes(pc.data[at..at + 8].try_into().expect("8 bytes"))
                })
                .collect(),
            _ => {
                return Err(ReadError::Decode(format!(
                    "field {} has unsupported type {} or offset {off}",
                    f.name, f.r#type
                )))
            }
        };
        fields.push((f.name.clone(), values));
    }
    Ok(DecodedFrame { t, fields })
}

fn decode_grid(t: f64, data: &[u8]) -> Result<DecodedGrid, ReadError> {
    use foxglove::packed_element_field::NumericType;
    let g = foxglove::Grid::decode(data).map_err(|e| ReadError::Decode(e.to_string()))?;
    let bad = |what: &str| ReadError::Decode(format!("grid: {what}"));
    let field = g.fields.first().ok_or_else(|| bad("no field"))?;
    let size = match NumericType::try_from(field.r#type) {
        Ok(NumericType::Float32) => 4,
        Ok(NumericType::Float64) => 8,
        _ => return Err(bad("unsupported type")),
    };
    let nx = g.column_count as usize;
    let (row, cell) = (g.row_stride as usize, g.cell_stride as usize);
    if nx == 0 || cell < size || row < nx * cell || g.data.len() % row != 0 {
        return Err(bad("inconsistent strides"));
    }
    let ny = g.data.len() / row;
    let mut values = Vec::with_capacity(nx * ny);
    for j in 0..ny {
        for i in 0..nx {
            let at = j * row + i * cell + field.offset as usize;
            values.push(if size == 4 {
                f32::from_le_bytes(g.data[at..at + 4].try_into().expect("4 bytes")) as f64
            } else {
                f64::from_le_bytes(g.data[at..at + 8].try_into().expect("8 bytes"))
            });
        }
    }
    let pos = g.pose.and_then(|p| p.position).unwrap_or_default();
    let cs = g.cell_size.unwrap_or_default();
    Ok(DecodedGrid {
        t,
        name: field.name.clone(),
        corner: [pos.x, pos.y],
        spacing: [cs.x, cs.y],
        nx,
        ny,
        values,
    })
}
