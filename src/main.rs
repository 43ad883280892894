//! The `pointd` binary: argument parsing and dispatch to `serve` (the service), `run` (one job on
//! files, for CI scripts), `client` (a running service from the shell), `openapi`, `bench` and
//! `completions`.

use std::process::ExitCode;

use clap::{CommandFactory, Parser, Subcommand};

use pointd::config::Config;

#[derive(Parser)]
#[command(
    name = "pointd",
    version,
    about = "Point-cloud processing service (Open3D-compatible jobs over HTTP)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the HTTP service (SQLite in --data-dir).
    Serve(Config),
    /// Run one job on local files, without a server. Exit codes: 0 ok, 1 the job failed,
    /// 2 the job file or params are invalid, 3 an input could not be read.
    Run(pointd::cli::RunArgs),
    /// Use a running service (docs/cli.md). Exit codes: 0 ok, 1 the job failed, 2 invalid request,
    /// 3 an input could not be read (a local file, or an id the service does not have), 4 the
    /// service is unreachable or failed (5xx).
    Client(pointd::cli::client::ClientArgs),
    /// Make, list and revoke the API keys of `serve --auth keys`, on its database (docs/auth.md).
    Keys(pointd::cli::keys::KeysArgs),
    /// Print the OpenAPI document.
    Openapi,
    /// Time every operation on generated LiDAR-like clouds and print points/s (and MB/s for I/O).
    Bench(pointd::bench::BenchArgs),
    /// Print a shell completion script, e.g. `pointd completions bash > ~/.local/share/bash-completion/completions/pointd`.
    Completions {
        #[arg(value_enum)]
        shell: clap_complete::Shell,
    },
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("POINTD_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    if !matches!(cli.command, Command::Serve(_)) {
        // A command-line tool piped into `head` should end quietly when the pipe closes, as `cat`
        // does, not panic in `println!` (Rust ignores SIGPIPE by default). The server keeps
        // ignoring it: a client hanging up must not kill it.
        // SAFETY: at startup, before any thread exists; SIG_DFL is a valid disposition.
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        }
    }
    match cli.command {
        Command::Serve(cfg) => {
            let rt = match tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()
            {
                Ok(rt) => rt,
                Err(e) => {
                    eprintln!("pointd: cannot start the runtime: {e}");
                    return ExitCode::FAILURE;
                }
            };
            match rt.block_on(pointd::app::serve(cfg)) {
                Ok(()) => ExitCode::SUCCESS,
                Err(e) => {
                    eprintln!("pointd: {e}");
                    ExitCode::FAILURE
                }
            }
        }
        Command::Keys(args) => match pointd::cli::keys::run(&args) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("pointd keys: {e}");
                ExitCode::from(2)
            }
        },
        Command::Openapi => {
            println!("{}", pointd::http::openapi_json());
            ExitCode::SUCCESS
        }
        Command::Bench(args) => match pointd::bench::run(args) {
            Ok(_) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("pointd bench: {e}");
                ExitCode::FAILURE
            }
        },
        Command::Run(args) => match pointd::cli::run(&args) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("{}", e.to_json());
                ExitCode::from(e.exit)
            }
        },
        Command::Client(args) => match pointd::cli::client::run(&args) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("{}", e.body);
                ExitCode::from(e.exit)
            }
        },
        Command::Completions { shell } => {
            // Into memory first: clap_complete panics on a write error, and a closed pipe
            // (`| head`) is not one worth a backtrace.
            let mut script = Vec::new();
            clap_complete::generate(shell, &mut Cli::command(), "pointd", &mut script);
            match std::io::Write::write_all(&mut std::io::stdout(), &script) {
                Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => {
                    eprintln!("pointd completions: {e}");
                    ExitCode::FAILURE
                }
                _ => ExitCode::SUCCESS,
            }
        }
    }
}
