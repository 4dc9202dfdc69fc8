//! Safetensors shards read tensor by tensor with positioned reads.
//!
//! A memory-mapped checkpoint keeps every page it touched resident beside the converted
//! tensors until the map is dropped, so loading peaked at twice the weights. Reading each
//! tensor into its own buffer peaks at the weights plus one tensor.

use std::collections::HashMap;
use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context};
use candle_core::{DType, Device, Result, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;

/// Where one tensor's bytes are.
struct Entry {
    shard: usize,
    dtype: DType,
    shape: Vec<usize>,
    start: u64,
    len: usize,
}

pub struct ShardReader {
    shards: Vec<(PathBuf, File)>,
    entries: HashMap<String, Entry>,
    /// Bytes of the tensors handed out, after conversion: the model's weights.
    delivered: Arc<AtomicUsize>,
}

impl ShardReader {
    /// Reads the headers of every shard; a tensor named twice is an error.
    pub fn open(files: &[PathBuf]) -> anyhow::Result<Self> {
        let mut shards = Vec::new();
        let mut entries = HashMap::new();
        for (i, path) in files.iter().enumerate() {
            let file =
                File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
            let mut size = [0u8; 8];
            file.read_exact_at(&mut size, 0)
                .with_context(|| format!("{}: truncated safetensors header", path.display()))?;
            let header_len = u64::from_le_bytes(size) as usize;
            let file_len = file.metadata()?.len();
            if header_len as u64 + 8 > file_len {
                bail!(
                    "{}: header of {header_len} bytes in a file of {file_len}",
                    path.display()
                );
            }
            let mut header = vec![0u8; header_len];
            file.read_exact_at(&mut header, 8)?;
            let metadata: safetensors::tensor::Metadata = serde_json::from_slice(&header)
                .with_context(|| format!("{}: bad safetensors header", path.display()))?;
            let data_start = 8 + header_len as u64;
            for (name, info) in metadata.tensors() {
                let (begin, end) = info.data_offsets;
                let dtype = DType::try_from(info.dtype)
                    .with_context(|| format!("{}: tensor {name}", path.display()))?;
                let bytes = info.shape.iter().product::<usize>() * dtype.size_in_bytes();
                if end < begin || end - begin != bytes {
                    bail!(
                        "{}: tensor {name}: offsets {begin}..{end} do not hold its {:?} {:?}",
                        path.display(),
                        dtype,
                        info.shape
                    );
                }
                if data_start + end as u64 > file_len {
                    bail!(
                        "{}: tensor {name} runs past the end of the file (truncated?)",
                        path.display()
                    );
                }
                let entry = Entry {
                    shard: i,
                    dtype,
                    shape: info.shape.clone(),
                    start: data_start + begin as u64,
                    len: end - begin,
                };
                if entries.insert(name.clone(), entry).is_some() {
                    bail!("tensor {name} is in more than one shard");
                }
            }
            shards.push((path.clone(), file));
        }
        Ok(Self {
            shards,
            entries,
            delivered: Arc::default(),
        })
    }

    /// A counter of the bytes this reader hands out, readable after the reader is gone.
    pub fn delivered_bytes(&self) -> Arc<AtomicUsize> {
        self.delivered.clone()
    }

    fn read(&self, name: &str) -> Result<Tensor> {
        let entry = self.entries.get(name).ok_or_else(|| not_found(name))?;
        let (path, file) = &self.shards[entry.shard];
        let mut bytes = vec![0u8; entry.len];
        file.read_exact_at(&mut bytes, entry.start).map_err(|e| {
            candle_core::Error::Msg(format!(
                "{}: cannot read tensor {name}: {e}",
                path.display()
            ))
        })?;
        Tensor::from_raw_buffer(&bytes, entry.dtype, &entry.shape, &Device::Cpu)
    }
}

/// The tensor a backend found for `name`, if it has the shape the model asked for.
pub(crate) fn of_shape(tensor: Tensor, shape: Shape, name: &str) -> Result<Tensor> {
    if tensor.shape() != &shape {
        Err(candle_core::Error::UnexpectedShape {
            msg: format!("shape mismatch for {name}"),
            expected: shape,
            got: tensor.shape().clone(),
        }
        .bt())?
    }
    Ok(tensor)
}

/// A tensor a backend hands out, its bytes added to the backend's count.
pub(crate) fn counted(delivered: &AtomicUsize, tensor: Tensor) -> Tensor {
    let bytes = tensor.elem_count() * tensor.dtype().size_in_bytes();
    delivered.fetch_add(bytes, Ordering::Relaxed);
    tensor
}

/// The error of a backend without `name`.
pub(crate) fn not_found(name: &str) -> candle_core::Error {
    candle_core::Error::CannotFindTensor {
        path: name.to_string(),
    }
    .bt()
}

impl SimpleBackend for ShardReader {
    fn get(
        &self,
        shape: Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> Result<Tensor> {
        of_shape(self.get_unchecked(name, dtype, dev)?, shape, name)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> Result<Tensor> {
        let tensor = self.read(name)?.to_dtype(dtype)?.to_device(dev)?;
        Ok(counted(&self.delivered, tensor))
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.entries.contains_key(name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn write_two(path: &Path) {
        let dev = Device::Cpu;
        let tensors = HashMap::from([
            (
                "a".to_string(),
                Tensor::arange(0f32, 6., &dev)
                    .unwrap()
                    .reshape((2, 3))
                    .unwrap(),
            ),
            ("b".to_string(), Tensor::ones(4, DType::BF16, &dev).unwrap()),
        ]);
        candle_core::safetensors::save(&tensors, path).unwrap();
    }

    #[test]
    fn reads_and_converts_by_name() -> anyhow::Result<()> {
        let dir = tempfile::tempdir()?;
        let path = dir.path().join("model.safetensors");
        write_two(&path);
        let reader = ShardReader::open(&[path])?;
        let a = reader.get(
            (2, 3).into(),
            "a",
            candle_nn::Init::Const(0.),
            DType::F32,
            &Device::Cpu,
        )?;
        assert_eq!(
            a.to_vec2::<f32>()?,
            vec![vec![0., 1., 2.], vec![3., 4., 5.]]
        );
        let b = reader.get_unchecked("b", DType::F32, &Device::Cpu)?;
        assert_eq!(b.to_vec1::<f32>()?, vec![1.; 4]);
        let wrong = reader.get(
            (3, 2).into(),
            "a",
            candle_nn::Init::Const(0.),
            DType::F32,
            &Device::Cpu,
        );
        assert!(wrong
            .unwrap_err()
            .to_string()
            .contains("shape mismatch for a"));
        let missing = reader.get_unchecked("c", DType::F32, &Device::Cpu);
        assert!(missing.unwrap_err().to_string().contains('c'));
        Ok(())
    }

    #[test]
    fn truncated_shard_is_refused_at_open() -> anyhow::Result<()> {
        let dir = tempfile::tempdir()?;
        let path = dir.path().join("model.safetensors");
        write_two(&path);
        let len = std::fs::metadata(&path)?.len();
        File::options().write(true).open(&path)?.set_len(len - 3)?;
        let err = ShardReader::open(&[path])
            .err()
            .expect("a truncated file must fail");
        assert!(format!("{err:#}").contains("truncated"), "{err:#}");
        Ok(())
    }
}
