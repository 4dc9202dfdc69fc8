//! The PyTorch peer (`tests/reference/torch_peer.py`): the same checkpoint in PyTorch eager,
//! driven one step at a time so that its steps alternate with ours under the same load.

use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};

use anyhow::{bail, Context, Result};
use candle_core::DType;
use serde::{Deserialize, Serialize};

use crate::runtime::ComputeDevice;

/// What the peer says once its model is loaded and warmed up.
#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct PeerInfo {
    pub torch: String,
    pub threads: usize,
}

/// One peer step, timed inside the peer.
#[derive(Debug, Clone, Deserialize)]
pub struct PeerStep {
    pub step_ms: f64,
    pub vision_ms: f64,
    pub prefill_ms: f64,
    pub decode_ms: f64,
}

pub struct TorchPeer {
    child: Child,
    stdin: Option<ChildStdin>,
    stdout: BufReader<ChildStdout>,
    pub info: PeerInfo,
}

/// The peer script in this repository.
pub fn default_script() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/reference/torch_peer.py")
}

/// The model the peer builds: the same checkpoint (or, for generated weights, its config
/// with PyTorch's own random init: the timing is the same), device and dtype as ours.
pub struct PeerModel<'a> {
    pub checkpoint: &'a Path,
    pub random_weights: bool,
    pub device: ComputeDevice,
    pub dtype: DType,
}

impl PeerModel<'_> {
    fn args(&self) -> Vec<String> {
        let dtype = match self.dtype {
            DType::F16 => "float16",
            DType::BF16 => "bfloat16",
            _ => "float32",
        };
        let mut args = vec![
            "--checkpoint".into(),
            self.checkpoint.display().to_string(),
            "--device".into(),
            self.device.to_string(),
            "--dtype".into(),
            dtype.into(),
        ];
        if self.random_weights {
            args.push("--random-init".into());
        }
        args
    }
}

impl TorchPeer {
    pub fn spawn(
        python: &Path,
        script: &Path,
        model: &PeerModel,
        threads: usize,
        prompt_ids: &[u32],
        action_tokens: usize,
    ) -> Result<Self> {
        let ids: Vec<String> = prompt_ids.iter().map(u32::to_string).collect();
        let mut child = Command::new(python)
            .arg(script)
            .args(model.args())
            .args(["--threads", &threads.to_string()])
            .args(["--prompt-ids", &ids.join(",")])
            .args(["--action-tokens", &action_tokens.to_string()])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .with_context(|| {
                format!(
                    "cannot start the peer {} {}",
                    python.display(),
                    script.display()
                )
            })?;
        let stdin = child.stdin.take();
        let stdout = BufReader::new(child.stdout.take().context("peer stdout")?);
        let mut peer = Self {
            child,
            stdin,
            stdout,
            info: PeerInfo {
                torch: String::new(),
                threads: 0,
            },
        };
        peer.info = serde_json::from_str(&peer.read_line()?).context("peer's ready line")?;
        Ok(peer)
    }

    fn read_line(&mut self) -> Result<String> {
        let mut line = String::new();
        if self.stdout.read_line(&mut line)? == 0 {
            let status = self.child.wait()?;
            bail!("the PyTorch peer exited ({status}); its error is printed above");
        }
        Ok(line)
    }

    pub fn step(&mut self) -> Result<PeerStep> {
        let stdin = self.stdin.as_mut().context("peer closed")?;
        writeln!(stdin, "step")?;
        stdin.flush()?;
        let line = self.read_line()?;
        serde_json::from_str(&line).with_context(|| format!("peer step line {line:?}"))
    }
}

impl Drop for TorchPeer {
    fn drop(&mut self) {
        // EOF on stdin ends the peer's loop.
        self.stdin.take();
        let _ = self.child.wait();
    }
}
