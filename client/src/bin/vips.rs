//! `vips`: the command-line client and load tester of the vips pose-space service.

use clap::Parser;

#[tokio::main]
async fn main() -> std::process::ExitCode {
    let cli = client::cli::Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    match client::cli::run(cli).await {
        Ok(0) => std::process::ExitCode::SUCCESS,
        Ok(code) => std::process::ExitCode::from(u8::try_from(code).unwrap_or(1)),
        Err(e) => {
            eprintln!("vips: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}
