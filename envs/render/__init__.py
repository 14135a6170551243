"""Pure-JAX RGB-D + segmentation renderer of MuJoCo scenes: an analytic ray caster.

``RayCaster(mj_model)`` compiles the model once (``scene.compile_scene``: everything that does not move — which
geoms are visible, their types, sizes and colours, the half-spaces of convex meshes and the lights).
``RayCaster.render(geom_xpos, geom_xmat, rig, height, width)`` then casts one ray per pixel for every camera of a
``Rig`` against the geoms at the given poses (``mjx.Data`` or ``mujoco.MjData`` ``geom_xpos`` / ``geom_xmat``) and
returns ``Obs(rgb, depth, seg)``. It is pure JAX: jit it, vmap it over scenes and over rigs; the same code runs on
CPU and GPU. Modules: ``scene`` (the compiler, numpy), ``intersect`` (rays and the nearest hit per pixel),
``shade`` (normals and lighting), ``caster`` (``render_scene``, ``RayCaster``).

Conventions (docs/CONTRACTS.md §3): OpenCV cameras, pixel (i, j) samples image point (j + 0.5, i + 0.5); the ray of
a pixel is ``d = R K^-1 (u, v, 1)``, whose camera z component is 1, so the ray parameter of a hit *is* its metric
z-depth. Depth is 0 and seg is -1 where nothing was hit; seg holds MuJoCo geom ids.

What is matched against MuJoCo's OpenGL renderer (``mujoco.Renderer``; tests/test_render.py):

- Geometry: plane (finite ``size[0:2]`` half extents; a size of 0 is infinite in that direction, as MuJoCo draws
  it; visible from its front (+z) side only: MuJoCo draws a plane seen from behind 30 % transparent, which we do
  not), sphere, capsule, ellipsoid, cylinder, box, and convex meshes as the intersection of their convex hull's
  face planes. Intersections are exact; MuJoCo's GL draws curved geoms as polygons (``visual/quality`` numslices x
  numstacks), which differ from the exact surface by up to ~0.5 % of the radius. Hits nearer than MuJoCo's near
  plane or farther than its far plane (``vis.map.znear / zfar * stat.extent``) are clipped as in GL.
- Colour: the fixed-function OpenGL lighting that MuJoCo's classic renderer sets up: material ambient = diffuse =
  the geom's rgb (the material's rgba when the geom has a material and its own rgba is MuJoCo's default 0.5 0.5
  0.5 1), emission = material emission * rgb, specular = material specular with exponent 128 * shininess
  (Blinn-Phong, local viewer); the headlight (``vis.headlight``) is a directional light along the camera's view
  direction; model lights are directional or spot lights (GL spot cutoff / exponent, attenuation
  1 / (a0 + a1 d + a2 d^2) on all of a spot light's terms; a cutoff above 90 degrees means no cone, as GL rejects it
  and keeps its default); the global ambient is 0.3 only when there is no light at all; like GL, at most 8 lights
  are used (the headlight first). Lighting is evaluated per pixel; GL evaluates it per vertex and interpolates
  (Gouraud), which is the same for directional lights on flat faces and close elsewhere.
- Not modelled: shadows, reflections, textures, fog/haze, skybox, transparency (alpha < 1 is drawn opaque),
  smoothed vertex normals of meshes (hull faces are shaded flat; MuJoCo smooths across mesh edges where a vertex
  normal is within ~37 degrees of the face normal). Unsupported geom types (hfield, SDF, non-convex meshes, meshes
  with more than ``max_mesh_faces`` hull faces) and light types (point, image: MuJoCo 3.17's classic renderer does
  not position them) raise ValueError at construction.

Performance design (details in ``intersect``): per pixel one int32 key (depth bits + primitive id) is carried over a
static loop of geoms, so "nearest hit wins" is one ``min`` that XLA fuses into one loop; the key is materialised
once and decoded and shaded view by view in a ``lax.map``; no (pixels x geoms) array is ever formed.
"""

from __future__ import annotations

from envs.render.caster import Obs, RayCaster, render_scene
from envs.render.scene import CompiledScene, compile_scene

__all__ = ["Obs", "RayCaster", "render_scene", "CompiledScene", "compile_scene"]
