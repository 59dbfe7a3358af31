//! `vlngpt doctor`: proves libtorch is linked and says whether CUDA is usable.

use std::process::ExitCode;

use clap::Args;

/// Arguments of `vlngpt doctor`.
#[derive(Debug, Args)]
pub struct DoctorArgs {
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Runs the command.
pub fn run(args: &DoctorArgs) -> anyhow::Result<ExitCode> {
    let info = vlngpt_policy::torch_check::torch_info()?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&info)?);
    } else {
        println!("libtorch: linked (matmul check {:?})", info.matmul_check);
        println!("cpu threads: {}", info.cpu_threads);
        println!("cuda: {} ({} device(s)), cudnn: {}", info.cuda, info.cuda_devices, info.cudnn);
    }
    Ok(ExitCode::SUCCESS)
}
