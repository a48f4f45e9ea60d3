//! dfannotate: label deepfly disparity maps in the browser.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use deepfly_annotate::{Annotator, Server};
use deepfly_core::convert::{self, LabelFormat};
use deepfly_core::dataset::Dataset;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

#[derive(Parser)]
#[command(
    name = "dfannotate",
    version,
    about = "Box labelling of deepfly disparity maps in the browser"
)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Serve DATASET's labelling page (bound to 127.0.0.1 unless --host says otherwise).
    Serve {
        dataset: PathBuf,
        /// Port to listen on; 0 picks a free one (the printed URL names it).
        #[arg(long, default_value_t = 8080)]
        port: u16,
        /// Address to listen on; 0.0.0.0 lets other machines label too (no authentication).
        #[arg(long, default_value = "127.0.0.1")]
        host: String,
        /// Suggest boxes: `auto` (the automatic labeller) or an exported MODEL.safetensors.
        #[arg(long)]
        suggest: Option<deepfly_annotate::Suggest>,
    },
    /// Write the labelled and verified maps' labels as COCO, YOLO or VOC into DIR.
    Export {
        dataset: PathBuf,
        #[arg(long)]
        format: LabelFormat,
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Read COCO, YOLO or VOC labels into DATASET (checked whole before anything is written).
    Import {
        dataset: PathBuf,
        #[arg(long)]
        format: LabelFormat,
        #[arg(short, long)]
        input: PathBuf,
    },
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Cmd::Serve {
            dataset,
            port,
            host,
            suggest,
        } => {
            let mut a = Annotator::open(&dataset)
                .with_context(|| format!("opening {} for labelling", dataset.display()))?;
            if let Some(s) = &suggest {
                a = a.with_suggestions(s)?;
            }
            let address = format!("{host}:{port}");
            let server = Server::bind(&address).with_context(|| format!("serving on {address}"))?;
            println!(
                "dfannotate: labelling {} at http://{}/",
                dataset.display(),
                server.local_addr()
            );
            server.run(Arc::new(a), 4);
        }
        Cmd::Export {
            dataset,
            format,
            output,
        } => {
            let ds = Dataset::open(&dataset)
                .with_context(|| format!("opening {}", dataset.display()))?;
            let s = convert::export(&ds, format, &output)
                .with_context(|| format!("exporting {format} to {}", output.display()))?;
            println!("{}", s.message(format, &output));
        }
        Cmd::Import {
            dataset,
            format,
            input,
        } => {
            let mut ds = Dataset::open(&dataset)
                .with_context(|| format!("opening {}", dataset.display()))?;
            let s = convert::import(&mut ds, format, &input)
                .with_context(|| format!("importing {format} labels from {}", input.display()))?;
            println!("{}", s.message(format, &dataset));
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("dfannotate: {e:#}");
            ExitCode::FAILURE
        }
    }
}
