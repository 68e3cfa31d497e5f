// Primary visibility: rasterise the scene from the camera into world position and normal.

#if defined VERTEX_SHADER
uniform mat4 clip_from_world;
in vec3 in_position;
in vec3 in_normal;
in float in_material;
out vec3 v_position;
out vec3 v_normal;
flat out float v_material;
void main() {
    v_position = in_position;
    v_normal = in_normal;
    v_material = in_material;
    gl_Position = clip_from_world * vec4(in_position, 1.0);
}
#elif defined FRAGMENT_SHADER
in vec3 v_position;
in vec3 v_normal;
flat in float v_material;
layout(location = 0) out vec4 out_position;   // xyz, w = 1 where a surface was hit
layout(location = 1) out vec4 out_normal;     // xyz, w = material index
void main() {
    out_position = vec4(v_position, 1.0);
    out_normal = vec4(normalize(v_normal), v_material);
}
#endif
