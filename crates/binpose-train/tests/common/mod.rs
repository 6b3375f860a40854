//! Shared by the integration tests of this crate.

use linedet3d::LetrConfig;

/// A tiny detector (24 x 32 input, widths 8/16, d 16, one encoder and two decoder layers),
/// fast enough to train in a test.
pub fn tiny_network() -> LetrConfig {
    LetrConfig {
        backbone: "resnet18".into(),
        backbone_width: 8,
        num_stages: 2,
        layer1_num: 1,
        layer2_num: 0,
        enc_layers: 1,
        dec_layers: 2,
        dim_feedforward: 32,
        hidden_dim: 16,
        nheads: 2,
        num_queries: 4,
        second_enc_layers: 1,
        second_dec_layers: 2,
        second_dim_feedforward: 32,
        second_hidden_dim: 16,
        second_nheads: 2,
        input_height: 24,
        input_width: 32,
        ..LetrConfig::cpu()
    }
}
