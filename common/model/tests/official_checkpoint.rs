//! The generated checkpoint at `config/default.toml` is exactly the released one's tensor set:
//! every name and shape of `official-sota-state-dict.tsv` (the list of the official SOTA state
//! dict, in the shared spec beside the clone: `../shared/spec/official/`, or the file named by
//! `ALIGNDRIVE_OFFICIAL_TSV`), except the 53 BatchNorm `num_batches_tracked` counters (int64,
//! accepted and ignored at load), nothing more, and the 117,214,781 parameters the official
//! model has.

use std::collections::BTreeMap;
use std::path::PathBuf;

use aligndrive_config::{Config, DEFAULT_TOML};
use aligndrive_model::graph::Graph;
use aligndrive_nn::WeightSource;

/// The official parameter count (the paper's 117.2 M; the TSV's header and its `param` rows).
const OFFICIAL_PARAMETERS: usize = 117_214_781;

fn tsv_path() -> PathBuf {
    std::env::var_os("ALIGNDRIVE_OFFICIAL_TSV")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("../../../shared/spec/official/official-sota-state-dict.tsv")
        })
}

/// name -> (shape, numel, is a parameter).
fn official() -> BTreeMap<String, (Vec<usize>, usize, bool)> {
    let path = tsv_path();
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "cannot read the official state-dict list {} ({e}): it is expected in the shared spec \
             beside the workspace (`../shared/spec/official/official-sota-state-dict.tsv`); set \
             ALIGNDRIVE_OFFICIAL_TSV=/path/to/it for another layout",
            path.display()
        )
    });
    let mut out = BTreeMap::new();
    for line in text.lines() {
        if line.starts_with('#') || line.starts_with("name\t") || line.trim().is_empty() {
            continue;
        }
        let cols: Vec<&str> = line.split('\t').collect();
        assert!(cols.len() >= 4, "malformed TSV line `{line}`");
        let shape: Vec<usize> = cols[1]
            .trim_matches(|c| c == '[' || c == ']')
            .split(',')
            .filter(|s| !s.trim().is_empty())
            .map(|s| s.trim().parse().expect("shape"))
            .collect();
        let numel = cols[2].parse().expect("numel");
        out.insert(cols[0].to_string(), (shape, numel, cols[3] == "param"));
    }
    out
}

#[test]
fn generated_default_checkpoint_is_the_official_tensor_set() {
    let official = official();
    assert_eq!(
        official.len(),
        2160,
        "the TSV lists the 2,160 official tensors"
    );
    let cfg = Config::from_toml_str(DEFAULT_TOML, "config/default.toml").expect("default");
    let src = WeightSource::generator(cfg.weights.seed);
    Graph::load(&src.root(), &cfg).expect("load");
    let report = src.finish(false).expect("strict");
    let got: BTreeMap<String, Vec<usize>> = src
        .resolved_tensors()
        .into_iter()
        .map(|(n, s, _)| (n, s))
        .collect();

    let want: BTreeMap<&String, &Vec<usize>> = official
        .iter()
        .filter(|(n, _)| !n.ends_with("num_batches_tracked"))
        .map(|(n, (s, _, _))| (n, s))
        .collect();
    assert_eq!(want.len(), 2160 - 53);
    let missing: Vec<_> = want.keys().filter(|n| !got.contains_key(**n)).collect();
    let extra: Vec<_> = got.keys().filter(|n| !official.contains_key(*n)).collect();
    let wrong: Vec<_> = want
        .iter()
        .filter_map(|(n, s)| got.get(*n).filter(|g| g != s).map(|g| (n, g, s)))
        .collect();
    assert!(
        missing.is_empty() && extra.is_empty() && wrong.is_empty(),
        "missing {} {:?}\nextra {} {:?}\nwrong shape {} {:?}",
        missing.len(),
        &missing[..missing.len().min(8)],
        extra.len(),
        &extra[..extra.len().min(8)],
        wrong.len(),
        &wrong[..wrong.len().min(8)]
    );
    assert_eq!(got.len(), want.len());
    assert_eq!(report.tensors, want.len());

    let params: usize = official
        .iter()
        .filter(|(_, (_, _, p))| *p)
        .map(|(_, (_, n, _))| n)
        .sum();
    assert_eq!(params, OFFICIAL_PARAMETERS, "the TSV's parameter rows");
    let generated_params: usize = got
        .iter()
        .filter(|(n, _)| official[*n].2)
        .map(|(_, s)| s.iter().product::<usize>())
        .sum();
    assert_eq!(generated_params, OFFICIAL_PARAMETERS);
    // The load report counts every loaded value: parameters plus the float buffers (BN running
    // statistics, frozen sin-cos tables), without the int64 counters.
    let buffers: usize = official
        .iter()
        .filter(|(n, (_, _, p))| !*p && !n.ends_with("num_batches_tracked"))
        .map(|(_, (_, n, _))| n)
        .sum();
    assert_eq!(report.parameters, OFFICIAL_PARAMETERS + buffers);
}
