// Shared declarations: the light and material tables, the fog box, shadow lookups.
// Names follow the thesis: sigma_t extinction, rho albedo, L_m ambient.

const float PI = 3.14159265358979;
const float INV_4PI = 0.0795774715459477;  // isotropic phase function f

const int LIGHT_SPHERE = 0;
const int LIGHT_DISTANT = 1;
const float LOBE_CELL = 1.0;    // Light.lobe.w (render/lighttable.py LOBE_CELL, LOBE_DOME)
const float LOBE_DOME = 2.0;

struct Light {
    vec4 position_kind;     // xyz world position; w LIGHT_* kind
    vec4 axis_radius;       // xyz world emission axis (the light's -Z); w sphere radius, or a
                            // distant light's shadow-map half width
    vec4 intensity_slot;    // rgb radiant intensity I (sphere) or illuminance E (distant); w shadow slot, -1 none
    vec4 shaping;           // x cone angle (rad), y softness, z focus, w 1 when ShapingAPI applies
    vec4 focus_tint;        // rgb focus tint
    vec4 lobe;              // w LOBE_CELL: a cell of an area light (usdfog/emitters.py), xyz its surface's
                            // world normal: emission falls off as the cosine to it, none behind;
                            // w LOBE_DOME: a direction of a dome, seen where view rays meet no geometry
    mat4 light_from_world;  // distant lights: world -> (shadow u, v in [0,1], depth along the axis)
};

struct Material {
    vec4 kd;                // rgb diffuse albedo
    vec4 ks_alpha;          // rgb specular albedo, w GGX roughness alpha
};

layout(std430, binding = 1) readonly buffer Lights { Light lights[]; };

// The kind of light i (LIGHT_*). frame.glsl is built per kind (LIGHT_KIND), so that its branches
// on the kind fold away: llvmpipe runs both sides of every `if`, uniform or not.
int light_kind(int i) {
#ifdef LIGHT_KIND
    return LIGHT_KIND;
#else
    return int(lights[i].position_kind.w);
#endif
}
layout(std430, binding = 2) readonly buffer Materials { Material materials[]; };

// Cube shadow-map faces: forward, right, up. The shadow pass and the lookup both read this table.
const vec3 FACE_FORWARD[6] = vec3[6](vec3(1, 0, 0), vec3(-1, 0, 0), vec3(0, 1, 0),
                                     vec3(0, -1, 0), vec3(0, 0, 1), vec3(0, 0, -1));
const vec3 FACE_RIGHT[6] = vec3[6](vec3(0, 0, 1), vec3(0, 0, -1), vec3(1, 0, 0),
                                   vec3(1, 0, 0), vec3(-1, 0, 0), vec3(1, 0, 0));
const vec3 FACE_UP[6] = vec3[6](vec3(0, 1, 0), vec3(0, 1, 0), vec3(0, 0, -1),
                                vec3(0, 0, 1), vec3(0, 1, 0), vec3(0, 1, 0));
