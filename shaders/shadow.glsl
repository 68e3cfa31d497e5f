// Shadow maps: distance from a sphere light per cube face, or depth along a distant light's axis.

#include "common.glsl"

#if defined VERTEX_SHADER
uniform int light_index;
uniform int face;           // cube face 0..5 for sphere lights
uniform float near;
uniform float far;
in vec3 in_position;
out vec3 v_offset;          // from the light (sphere lights): its length is taken per fragment,
out float v_depth;          // since an interpolated length overestimates inside large triangles
void main() {
    Light light = lights[light_index];
    v_offset = vec3(0.0);
    if (int(light.position_kind.w) == LIGHT_SPHERE) {
        vec3 v = in_position - light.position_kind.xyz;
        float z = dot(v, FACE_FORWARD[face]);
        v_offset = v;
        v_depth = -1.0;
        // Perspective with w = z: NDC xy are tangents on the face, as the lookup computes them.
        float zc = z * (far + near) / (far - near) - 2.0 * far * near / (far - near);
        gl_Position = vec4(dot(v, FACE_RIGHT[face]), dot(v, FACE_UP[face]), zc, z);
    } else {
        vec3 p = (light.light_from_world * vec4(in_position, 1.0)).xyz;
        v_depth = p.z;
        gl_Position = vec4(p.xy * 2.0 - 1.0, p.z / far * 2.0 - 1.0, 1.0);
    }
}
#elif defined FRAGMENT_SHADER
in vec3 v_offset;
in float v_depth;
out float out_depth;
void main() {
    out_depth = v_depth < 0.0 ? length(v_offset) : v_depth;
}
#endif
