//! Times the lean forward pass of an exported model (batch 1) on a constant input:
//! `cargo run --release -p deepfly-infer --example forward -- MODEL.safetensors [RUNS]`.

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let path = args
        .next()
        .ok_or_else(|| anyhow::anyhow!("usage: forward MODEL.safetensors [RUNS]"))?;
    let runs: usize = args.next().map_or(Ok(10), |r| r.parse())?;
    let mut net = deepfly_infer::net::Network::load(std::path::Path::new(&path))?;
    let input = vec![0.5f32; net.input_len()];
    net.forward(&input)?;
    let mut ms: Vec<f64> = (0..runs)
        .map(|_| {
            let t = std::time::Instant::now();
            net.forward(&input).map(|_| t.elapsed().as_secs_f64() * 1e3)
        })
        .collect::<Result<_, _>>()?;
    ms.sort_by(f64::total_cmp);
    println!(
        "median {:.1} ms over {runs} runs (min {:.1})",
        ms[runs / 2],
        ms[0]
    );
    Ok(())
}
