// shaders/common/coop_enable.wgsl: the extensions of the cooperative-matrix
// kernels. First in their prelude: `enable` directives precede every
// declaration of a module.
enable f16;
enable wgpu_cooperative_matrix;
