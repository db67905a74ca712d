# %% [markdown]
# # BTF-SAR tour: fit, clusters, syntheses and a displaced render
#
# This is the script twin of `btfsar_tour.ipynb` (the notebook is generated from this file by
# `python notebooks/make_notebook.py`; edit this file, not the notebook).
#
# 1. render a synthetic BTF (a leather-like relief under the UBO2003 direction sampling),
# 2. fit the BTF-SAR model: range map, direction clusters, one multiscale SAR model per cluster,
# 3. show the clusters over the light hemisphere,
# 4. synthesize the smooth texture at several (light, view) directions, flat and bump-mapped,
# 5. render the range-map-displaced grid with pyrender offscreen and read the render log.
#
# Sizes come from environment variables so that CI can run it small:
# `TORCHBTF_NB_SIZE` (BTF image side), `TORCHBTF_NB_STEP` (keep every n-th direction),
# `TORCHBTF_NB_CLUSTERS`, `TORCHBTF_NB_RENDER` (render side), `TORCHBTF_NB_OUT` (figure folder).

# %%
import os
import sys
import time

import matplotlib

if "ipykernel" not in sys.modules:
    matplotlib.use("Agg")  # a script run writes figures instead of showing them
import matplotlib.pyplot as plt
import torch

import torchbtf
from torchbtf.data import synthetic_btf
from torchbtf.data.sampling import ubo81
from torchbtf.render import (
    Camera,
    Light,
    Scene,
    SceneObject,
    SceneRenderer,
    angles_to_vectors,
)

SIZE = int(os.environ.get("TORCHBTF_NB_SIZE", "64"))
STEP = int(os.environ.get("TORCHBTF_NB_STEP", "2"))
CLUSTERS = int(os.environ.get("TORCHBTF_NB_CLUSTERS", "12"))
RENDER = int(os.environ.get("TORCHBTF_NB_RENDER", "256"))
OUT = os.environ.get("TORCHBTF_NB_OUT", "notebook_out")
os.makedirs(OUT, exist_ok=True)

# %% [markdown]
# ## 1. A synthetic BTF
# Every `STEP`-th of the 81 UBO2003 directions, for views and lights alike.

# %%
directions = ubo81()[::STEP]
btf, truth = synthetic_btf(directions, size=SIZE, seed=0)
print("BTF", tuple(btf.shape), btf.encoding, f"{btf.nbytes_stored / 1e6:.1f} MB")

# %% [markdown]
# ## 2. Fit BTF-SAR

# %%
t = time.perf_counter()
model = torchbtf.BTFSAR(n_clusters=CLUSTERS, levels=2, periodic=True, progress=False)
model.fit(btf)
print(f"fitted {model.n_clusters} clusters in {time.perf_counter() - t:.1f} s")

# %% [markdown]
# ## 3. The clusters over the light hemisphere (view at the zenith)
# Each dot is a measured light direction, coloured by the cluster of (light, view = 0°, 0°).

# %%
lt = btf.light_angles
k = model.cluster_of(lt[:, 0], lt[:, 1], torch.zeros(len(lt)), torch.zeros(len(lt)))
vec = angles_to_vectors(lt[:, 0], lt[:, 1])
fig, ax = plt.subplots(1, 2, figsize=(9, 4))
ax[0].scatter(vec[:, 0], vec[:, 1], c=k.numpy(), cmap="tab20", s=60)
ax[0].set_aspect("equal")
ax[0].set_title("cluster of each light (view 0°)")
ax[1].imshow(model.height_map().numpy(), cmap="gray")
ax[1].set_title("range map (pixels)")
fig.savefig(os.path.join(OUT, "clusters.png"))

# %% [markdown]
# ## 4. Syntheses at several directions, flat and bump-mapped

# %%
queries = [(0.0, 0.0, 0.0, 0.0), (45.0, 0.0, 0.0, 0.0), (60.0, 180.0, 30.0, 0.0), (75.0, 90.0, 0.0, 0.0)]
fig, ax = plt.subplots(2, len(queries), figsize=(3 * len(queries), 6))
for j, (ti, pi, tv, pv) in enumerate(queries):
    for i, shading in enumerate(("none", "bump")):
        g = torch.Generator().manual_seed(j)
        img = model.synthesize(ti, pi, tv, pv, size=(2 * SIZE, 2 * SIZE), generator=g, shading=shading)
        ax[i, j].imshow(img.permute(1, 2, 0).clamp(0, 1).numpy())
        ax[i, j].set_title(f"θi {ti:.0f} φi {pi:.0f} / θv {tv:.0f} ({shading})", fontsize=8)
        ax[i, j].axis("off")
fig.savefig(os.path.join(OUT, "syntheses.png"))

# %% [markdown]
# ## 5. A displaced render
# The grid is displaced by the range map; the planner picks, per face, the cluster of the local
# (light, view) pair and the pyramid level its footprint needs; only those are synthesized.

# %%
scene = Scene(
    objects=[SceneObject(model=model, size=(2 * SIZE, 2 * SIZE), grid=min(2 * SIZE, 128), height_scale=1.0)],
    lights=[Light(direction=tuple(angles_to_vectors(50.0, 30.0).tolist()))],
    camera=Camera(position=(0.0, -1.0, 1.1), up=(0.0, 0.0, 1.0)),
    width=RENDER,
    height=RENDER,
)
with SceneRenderer(scene) as renderer:
    result = renderer.render()
    result.save(os.path.join(OUT, "render.png"), os.path.join(OUT, "render_depth.exr"))
log = result.log
print(f"clusters computed {[e['cluster'] for e in log.clusters_computed]}, "
      f"skipped {len(log.clusters_skipped['object0'])} of {model.n_clusters}, "
      f"skip_levels {log.skip_levels['object0']}")
fig, ax = plt.subplots(1, 2, figsize=(9, 4))
ax[0].imshow(result.srgb().permute(1, 2, 0).numpy())
ax[0].set_title("displaced render")
ax[1].imshow(result.depth.numpy(), cmap="magma")
ax[1].set_title("depth")
fig.savefig(os.path.join(OUT, "render_figure.png"))
