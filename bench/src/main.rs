//! The `confmerge` command.

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

use confmerge_bench::*;
use confmerge_env::{Recording, ScenarioConfig};

#[derive(Parser, Debug)]
#[command(
    name = "confmerge",
    version,
    about = "Safe merging in mixed traffic with confidence: simulate, train, calibrate, evaluate"
)]
struct Cli {
    /// Scenario config (.toml or .json); defaults to the built-in scenario.
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// The whole reproduction: simulate, train, calibrate, open-loop coverage, closed-loop sweep.
    Reproduce {
        #[arg(long, default_value = "results")]
        out: PathBuf,
        /// A small version for tests and CI.
        #[arg(long)]
        quick: bool,
    },
    /// Open-loop coverage on real data (NGSIM US-101 format): train, calibrate and test on a
    /// seeded split of its vehicles, or test on the vehicles of `--test`.
    Coverage {
        #[arg(long)]
        ngsim: PathBuf,
        /// A separate test file in the same format (vehicles never seen in training).
        #[arg(long)]
        test: Option<PathBuf>,
        #[arg(long, default_value = "results")]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// One episode's full recording: every vehicle every step as CSV in `--out`, the policy's
    /// plan at every step in `<out>_plans.csv`, and the episode row (merge record) on stdout.
    Simulate {
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value = "conformal")]
        policy: String,
        #[arg(long, default_value_t = 0.1)]
        eps: f64,
        /// Folder with model.json and calibration.json (from `reproduce`).
        #[arg(long, default_value = "results")]
        model_dir: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// The closed-loop sweep from a saved model and calibration.
    Sweep {
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "conformal,naive,gaussian,oracle,gap-acceptance"
        )]
        policies: Vec<String>,
        #[arg(long, value_delimiter = ',', default_value = "0.1,0.05,0.01")]
        eps: Vec<f64>,
        #[arg(long, default_value_t = 1000)]
        seeds: usize,
        #[arg(long, default_value = "results")]
        model_dir: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
}

fn load_tools(scenario: ScenarioConfig, dir: &std::path::Path) -> Result<Toolbox, String> {
    Toolbox::load(scenario, dir).map_err(|e| e.to_string())
}

fn run(cli: Cli) -> Result<(), String> {
    let scenario = match &cli.config {
        Some(p) => ScenarioConfig::from_path(p).map_err(|e| e.to_string())?,
        None => ScenarioConfig::default(),
    };
    match cli.command {
        Command::Reproduce { out, quick } => {
            let cfg = if quick {
                ReproduceConfig::quick(out)
            } else {
                ReproduceConfig::full(out)
            };
            let (summary, _) = reproduce(&cfg, &scenario).map_err(|e| e.to_string())?;
            println!("{}", summary_markdown(&summary));
        }
        Command::Coverage { ngsim, test, out, seed } => {
            let train = confmerge_predict::TrainConfig::default();
            let rows = ngsim_study(&ngsim, test.as_deref(), &out, seed, &train, &[0.1, 0.05, 0.01])
                .map_err(|e| e.to_string())?;
            println!("| predictor | bound | 1-eps | coverage | mean width (s) |\n|---|---|---|---|---|");
            for r in rows {
                println!(
                    "| {} | {} | {:.2} | {:.4} | {:.2} |",
                    r.predictor, r.bound, r.nominal, r.coverage, r.mean_width
                );
            }
        }
        Command::Simulate {
            seed,
            policy,
            eps,
            model_dir,
            out,
        } => {
            let tools = load_tools(scenario.clone(), &model_dir)?;
            let mut p = tools.policy(&policy, eps).map_err(|e| e.to_string())?;
            let mut rec = Recording::new(seed);
            let (row, _) = run_episode(&scenario, p.as_mut(), eps, seed, Some(&mut rec)).map_err(|e| e.to_string())?;
            write_file(&out, &rec.to_csv().map_err(|e| e.to_string())?).map_err(|e| e.to_string())?;
            let plans = out.with_file_name(format!(
                "{}_plans.csv",
                out.file_stem().map_or("episode".into(), |s| s.to_string_lossy())
            ));
            write_file(&plans, &rec.plans_to_csv().map_err(|e| e.to_string())?).map_err(|e| e.to_string())?;
            println!("{}", serde_json::to_string(&row).expect("serialises"));
        }
        Command::Sweep {
            policies,
            eps,
            seeds,
            model_dir,
            out,
        } => {
            let tools = load_tools(scenario, &model_dir)?;
            let (episodes, timings) = sweep(&tools, &policies, &eps, seeds, &out).map_err(|e| e.to_string())?;
            let summary = summary_rows(&episodes);
            write_csv(&out.join("episodes.csv"), &episodes).map_err(|e| e.to_string())?;
            write_csv(&out.join("summary.csv"), &summary).map_err(|e| e.to_string())?;
            write_csv(&out.join("timing_episodes.csv"), &timings).map_err(|e| e.to_string())?;
            write_file(&out.join("summary.md"), summary_markdown(&summary).as_bytes()).map_err(|e| e.to_string())?;
            println!("{}", summary_markdown(&summary));
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
