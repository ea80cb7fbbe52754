//! `aligndrive contracts`: every data topic's contract under a configuration: service name,
//! iceoryx2 type details, header fields, tensor layout (or struct fields), plus the effective
//! iceoryx2 configuration and the pipeline identity (`aligndrive_record::schema::contract_json`,
//! the recorder's schemas with the transport added). `--json` prints the document the Python
//! client (`tools/python`) reads; without it one line per topic.

use std::path::PathBuf;

/// Arguments of `contracts`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Configuration file (default: the embedded paper configuration); the environment's
    /// prefixes apply as for `run`.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Print the whole document as JSON.
    #[arg(long)]
    pub json: bool,
    /// Write the JSON document to this file instead of printing anything.
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
}

/// Prints (or writes) the contract document.
pub fn exec(args: Args) -> anyhow::Result<()> {
    let cfg = crate::load_config(args.config.as_deref())?;
    let doc = aligndrive_record::schema::contract_json(&cfg)?;
    if let Some(p) = &args.out {
        std::fs::write(p, format!("{doc:#}\n"))
            .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
        return Ok(());
    }
    if args.json {
        println!("{doc:#}");
        return Ok(());
    }
    println!(
        "schema v{}, iceoryx2 root {} prefix {}, {}",
        doc["schema_version"],
        doc["iceoryx2"]["root_path"].as_str().unwrap_or("?"),
        doc["iceoryx2"]["prefix"].as_str().unwrap_or("?"),
        aligndrive_contracts::PipelineId::of(&cfg)?
    );
    for topic in aligndrive_contracts::Topic::DATA {
        let key = topic.key();
        let t = &doc["topics"][key];
        let ipc = &t["ipc"];
        let p = &t["payload"];
        let what = match p["kind"].as_str() {
            Some("tensors") => format!(
                "[{}; {}] {} tensors, layout {}",
                ipc["payload_type"]["type_name"].as_str().unwrap_or("?"),
                p["words"],
                p["tensors"].as_array().map_or(0, Vec::len),
                p["layout_id"].as_str().unwrap_or("?")
            ),
            _ => format!(
                "{} ({} B)",
                ipc["payload_type"]["type_name"].as_str().unwrap_or("?"),
                p["bytes"]
            ),
        };
        println!(
            "{key:<20} {:<40} {what}, header {}",
            ipc["service"].as_str().unwrap_or("?"),
            ipc["user_header_type"]["type_name"].as_str().unwrap_or("?")
        );
    }
    Ok(())
}
