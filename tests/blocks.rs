//! Per-block parity: each block is fed its golden input (and the golden neighbour and
//! sample indices where it makes a discrete choice) and must reproduce its golden output:
//! to 1e-4 relative in float32, 1e-9 in float64. The discrete selections made from golden
//! scores must be identical. The checks are written once, instantiated for each backend's
//! modules (which have the same names), and run on every backend of `common::backends`.

mod common;

use candle_core::{Device, Tensor};
use common::{backend_name, backends, index_values, load_network, rel_err, values, Golden, Report};
use gctnet::Network;

const B: usize = 2;
const N: usize = 256;

struct Check<'a> {
    golden: &'a Golden,
    report: Report,
    tol: f64,
}

impl Check<'_> {
    fn close(&mut self, name: &str, got: candle_core::Result<Tensor>) {
        let got = values(&got.unwrap_or_else(|e| panic!("{name}: {e}")));
        let want = self.golden.array(name).to_f64();
        if got.len() != want.len() {
            self.report.fail(format!(
                "{name}: {} values, golden has {}",
                got.len(),
                want.len()
            ));
            return;
        }
        self.report.check(name, rel_err(&got, &want), self.tol);
    }

    fn same(&mut self, name: &str, got: candle_core::Result<Tensor>) {
        let got = index_values(&got.unwrap_or_else(|e| panic!("{name}: {e}")));
        let want = self.golden.array(name).to_i64().expect("indices");
        self.report.check_equal(name, &got, &want);
    }
}

/// The golden inputs, on the device of the backend under test.
struct Fed<'a> {
    golden: &'a Golden,
    device: Device,
}

impl Fed<'_> {
    fn tensor(&self, name: &str, shape: &[usize]) -> Tensor {
        self.on_device(self.golden.tensor(name, shape))
    }

    fn indices(&self, name: &str, shape: &[usize]) -> Tensor {
        self.on_device(self.golden.indices(name, shape))
    }

    fn on_device(&self, t: Tensor) -> Tensor {
        t.to_device(&self.device).expect("to device")
    }
}

/// The checks of every block, for the modules under `$model` (`gctnet::model::fused` for the
/// fused engine, `gctnet::model::candle` for the candle graph).
macro_rules! block_checks {
    ($name:ident, $model:path) => {
        mod $name {
            #[allow(unused_imports)]
            use candle_core::Module;
            use candle_core::{Device, Tensor};
            use model::ds_block::DsBlock;
            use model::gcet::graph;
            use model::nn::{gather_columns, gather_rows, top_k};
            use model::GctNet;
            use $model as model;

            use super::common::{rel_err, rel_err_up_to_sign, Golden, Report};
            use super::{Check, Fed, B, N};

            fn ds_block(
                check: &mut Check,
                g: &Fed,
                ds: &DsBlock,
                s: &str,
                n: usize,
                cfg: &gctnet::Config,
            ) {
                let c = cfg.channels;
                let (m1, m2) = (cfg.gcet_clusters, cfg.gcgt_clusters);
                let name = |x: &str| format!("{s}.{x}");
                let feat = |x: &str| g.tensor(&name(x), &[B, c, n]);
                let input = if s == "ds_0" {
                    g.tensor("x", &[B, n, 4])
                } else {
                    g.tensor("ds_1.input", &[B, n, 6])
                };

                check.close(
                    &name("conv"),
                    input
                        .transpose(1, 2)
                        .and_then(|x| ds.conv.forward(&x.contiguous()?)?.relu()),
                );
                check.close(&name("res_module1"), ds.res_module1.forward(&feat("conv")));

                let knn = g.indices(&name("gc.knn"), &[B, n, cfg.k]);
                let edges = graph(&feat("res_module1"), &knn).expect("graph");
                let gc = &ds.gc;
                check.close(&name("gc.an"), gc.structure_context(&edges));
                check.close(&name("gc.mx"), gc.credible_context(&edges));
                check.close(&name("gc.ca"), gc.conv_group1.cluster(&feat("gc.an")));
                check.close(&name("gc.cm"), gc.conv_group2.cluster(&feat("gc.mx")));
                let clus = |x: &str| g.tensor(&name(x), &[B, c, m1]);
                let (ca, cm) = (clus("gc.ca"), clus("gc.cm"));
                check.close(&name("gc.a_self"), gc.inter1.forward(&ca, &ca, &ca));
                check.close(&name("gc.m_self"), gc.inter2.forward(&cm, &cm, &cm));
                check.close(&name("gc.a_cross"), gc.intra1.forward(&ca, &cm, &cm));
                check.close(&name("gc.m_cross"), gc.intra2.forward(&cm, &ca, &ca));
                check.close(
                    &name("gc.fa"),
                    gc.aff1.forward(&clus("gc.a_self"), &clus("gc.a_cross")),
                );
                check.close(
                    &name("gc.fm"),
                    gc.aff2.forward(&clus("gc.m_self"), &clus("gc.m_cross")),
                );
                check.close(
                    &name("gc.up_m"),
                    gc.conv_group3.recover(&clus("gc.fa"), &feat("gc.mx")),
                );
                check.close(
                    &name("gc.up_a"),
                    gc.conv_group4.recover(&clus("gc.fm"), &feat("gc.an")),
                );
                check.close(
                    &name("gc"),
                    gc.aff3.forward(&feat("gc.up_m"), &feat("gc.up_a")),
                );

                check.close(&name("res_module2"), ds.res_module2.forward(&feat("gc")));
                let h = feat("res_module2");
                check.close(&name("w0"), DsBlock::score(&ds.linear_0, &h));
                let n_sample = (n as f64 * cfg.sample_rate).floor() as usize;
                check.same(
                    &name("sample"),
                    top_k(&g.tensor(&name("w0"), &[B, n]), n_sample),
                );

                let sample = g.indices(&name("sample"), &[B, n_sample]);
                let guide = gather_columns(&h, &sample).expect("gather");
                let gsg = &ds.gsg;
                check.close(&name("gsg.cq"), gsg.conv_group1.cluster(&h));
                check.close(&name("gsg.cv"), gsg.conv_group2.cluster(&guide));
                let cq = g.tensor(&name("gsg.cq"), &[B, c, m2]);
                let cv = g.tensor(&name("gsg.cv"), &[B, c, m2]);
                check.close(&name("gsg.side"), gsg.side.forward(&cq));
                let rows = |t: &Tensor| t.transpose(1, 2).and_then(|t| t.contiguous());
                check.close(
                    &name("gsg.transformer"),
                    gsg.transformer
                        .forward(&rows(&cq).expect("t"), &rows(&cv).expect("t")),
                );
                check.close(&name("gsg"), gsg.forward(&h, &guide, &gctnet::Trace::off()));
                check.close(&name("w1"), DsBlock::score(&ds.linear_1, &feat("gsg")));
                let n_keep = (n as f64 * cfg.keep_rate).floor() as usize;
                check.same(
                    &name("keep"),
                    top_k(&g.tensor(&name("w1"), &[B, n]), n_keep),
                );
            }

            pub fn run(net: &GctNet, golden: &Golden, tol: f64, device: Device) -> Report {
                let cfg = net.config().clone();
                let g = Fed { golden, device };
                let mut check = Check {
                    golden,
                    report: Report::default(),
                    tol,
                };
                let (n1, n2) = (cfg.kept_after_first(N), cfg.kept_after_second(N));

                ds_block(&mut check, &g, &net.ds_0, "ds_0", N, &cfg);

                let keep0 = g.indices("ds_0.keep", &[B, n1]);
                let pick = |name: &str| -> Tensor {
                    let w = g.tensor(name, &[B, N, 1]);
                    gather_rows(&w, &keep0)
                        .and_then(|t| t.squeeze(2))
                        .expect("gather")
                };
                let x_kept = gather_rows(&g.tensor("x", &[B, N, 4]), &keep0).expect("gather");
                check.close(
                    "ds_1.input",
                    GctNet::second_input(&x_kept, &pick("ds_0.w0"), &pick("ds_0.w1")),
                );

                ds_block(&mut check, &g, &net.ds_1, "ds_1", n1, &cfg);

                let keep1 = g.indices("ds_1.keep", &[B, n2]);
                let feat = gather_columns(&g.tensor("ds_1.gsg", &[B, cfg.channels, n1]), &keep1)
                    .expect("gather");
                check.close("w2", net.linear.forward(&feat));

                let x_ds = g.tensor("ds_1.x_ds", &[B, n2, 4]);
                let w2 = g.tensor("w2", &[B, 2, n2]);
                let e = gctnet::GctNet::essential(&x_ds, &w2).unwrap_or_else(|e| panic!("E: {e}"));
                let e_flat: Vec<f64> = e
                    .iter()
                    .flat_map(|m| m.transpose().iter().copied().collect::<Vec<_>>())
                    .collect();
                check.report.check(
                    "E",
                    rel_err_up_to_sign(&e_flat, &golden.array("E").to_f64()),
                    tol,
                );

                let e_golden: Vec<Option<nalgebra::Matrix3<f64>>> = golden
                    .array("E")
                    .to_f64()
                    .chunks(9)
                    .map(|e| Some(nalgebra::Matrix3::from_row_slice(e)))
                    .collect();
                let ed: Vec<f64> = gctnet::GctNet::verify(&g.tensor("x", &[B, N, 4]), &e_golden)
                    .unwrap_or_else(|e| panic!("ed: {e}"))
                    .into_iter()
                    .flat_map(|d| d.expect("every golden pair has an E"))
                    .collect();
                check
                    .report
                    .check("ed", rel_err(&ed, &golden.array("ed").to_f64()), tol);

                check.report
            }
        }
    };
}

block_checks!(fused, gctnet::model::fused);
block_checks!(candle, gctnet::model::candle);

fn every_block_fed_its_golden_input(precision: &'static str, tol: f64) {
    let golden = Golden::new(precision, "b2_n256");
    for backend in backends() {
        let report = match load_network("gctnet-random.safetensors", golden.dtype(), &backend) {
            Network::Fused(net) => fused::run(&net, &golden, tol, Device::Cpu),
            Network::Candle(net) => candle::run(&net, &golden, tol, net.device().clone()),
            other => panic!("no block checks for {other:?}"),
        };
        report.finish(&format!(
            "{precision} b2_n256 on {}: every block fed its golden input",
            backend_name(&backend)
        ));
    }
}

#[test]
fn f32_every_block_fed_its_golden_input() {
    every_block_fed_its_golden_input("f32", 1e-4);
}

#[test]
fn f64_every_block_fed_its_golden_input() {
    every_block_fed_its_golden_input("f64", 1e-9);
}
