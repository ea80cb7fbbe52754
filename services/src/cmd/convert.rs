//! `aligndrive convert`: a PyTorch checkpoint (`.pth`, e.g. the released
//! `AlignDrive_SOTA_weights.pth`) to the safetensors file the runtime loads, validated strictly
//! against the configuration's whole graph: the check `check-weights` runs on a file.
//!
//! Reading is `aligndrive_checkpoint::read_pth` (no Python): names kept, floats to f32, int64
//! buffers kept. The converted tensors are written to `<output>.partial`, opened exactly as a
//! configured checkpoint is opened ([`aligndrive_nn::WeightSource::from_file`]) and built against
//! every stage ([`crate::weights::build_all`]: missing, unexpected, wrong shape, non-float and
//! non-finite tensors all named, `[weights].allow_unexpected` honoured). Only a file that passes
//! is renamed to `<output>`; otherwise nothing is left behind.

use std::path::{Path, PathBuf};

use aligndrive_checkpoint::{Layout, TorchCheckpoint};
use aligndrive_nn::WeightSource;
use anyhow::Context as _;

/// Arguments of `convert`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The PyTorch checkpoint (the zip format `torch.save` writes), e.g.
    /// `AlignDrive_SOTA_weights.pth`.
    #[arg(long)]
    pub input: PathBuf,
    /// Output `.safetensors` file; written only if the weights match the configuration's graph.
    #[arg(long)]
    pub output: PathBuf,
    /// Configuration the weights must match (default: the embedded paper configuration).
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// One line on what was read: tensors, dtypes, where the state dict was, what was skipped.
fn summary(input: &Path, ck: &TorchCheckpoint) -> String {
    let dtypes: Vec<String> = ck
        .dtype_counts()
        .iter()
        .map(|(d, n)| format!("{n} {}", d.name()))
        .collect();
    let mut s = format!(
        "{}: {} tensors ({}), {} values",
        input.display(),
        ck.tensors.len(),
        dtypes.join(", "),
        ck.numel()
    );
    match ck.layout {
        Layout::StateDictKey if ck.other_keys.is_empty() => s.push_str("; from its `state_dict`"),
        Layout::StateDictKey => s.push_str(&format!(
            "; from its `state_dict` (also in the file, not converted: {})",
            ck.other_keys.join(", ")
        )),
        Layout::Bare => s.push_str("; the whole file is the state dict"),
    }
    if ck.stripped_module_prefix > 0 {
        s.push_str(&format!(
            "; `module.` stripped from {} names",
            ck.stripped_module_prefix
        ));
    }
    s
}

/// Reads, converts, validates, and only then writes `--output`.
pub fn exec(args: Args) -> anyhow::Result<()> {
    let cfg = crate::load_config(args.config.as_deref())?;
    let config_desc = match &args.config {
        Some(p) => p.display().to_string(),
        None => "the embedded configuration".into(),
    };
    if args.input == args.output {
        anyhow::bail!(
            "--output {} is the input file; choose another path (e.g. with .safetensors)",
            args.output.display()
        );
    }
    let ck = aligndrive_checkpoint::read_pth(&args.input)?;
    println!("{}", summary(&args.input, &ck));

    let mut partial = args.output.clone().into_os_string();
    partial.push(".partial");
    let partial = PathBuf::from(partial);
    ck.write_safetensors(&partial)?;
    drop(ck);
    let validated = WeightSource::from_file(&partial)
        .map_err(crate::weights::WeightsError::Check)
        .and_then(|src| crate::weights::build_all(&cfg, &src));
    let report = match validated {
        Ok(r) => r,
        Err(e) => {
            // Best effort: the staged file is worthless, and its absence is not an error.
            let _ = std::fs::remove_file(&partial);
            return Err(anyhow::Error::new(e).context(format!(
                "the tensors of {} do not match the graph of {config_desc} (nothing written to \
                 {}); convert against the configuration the checkpoint was trained with",
                args.input.display(),
                args.output.display()
            )));
        }
    };
    std::fs::rename(&partial, &args.output).with_context(|| {
        format!(
            "cannot move {} to {}",
            partial.display(),
            args.output.display()
        )
    })?;
    println!(
        "{}: weights OK against {config_desc}: {} tensors, {} parameters{}",
        args.output.display(),
        report.tensors,
        report.parameters,
        if report.unexpected.is_empty() {
            String::new()
        } else {
            format!(
                ", {} unused tensors allowed by [weights].allow_unexpected",
                report.unexpected.len()
            )
        }
    );
    Ok(())
}
