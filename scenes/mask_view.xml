<scene version="3.0.0">
    <!-- A fixed view of a flexicubes shape, rendered as 1 - mask (black object
         in a white environment). Used by the EXR image comparison test. -->
    <default name="resolution" value="16"/>
    <default name="spp" value="256"/>
    <integrator type="prb_projective">
        <integer name="max_depth" value="1"/>
        <integer name="sppi" value="0"/>
        <integer name="sppc" value="0"/>
    </integrator>
    <sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world">
            <lookat origin="2.0, 1.5, 2.4" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="64"/>
            <integer name="height" value="64"/>
            <string name="pixel_format" value="luminance"/>
            <rfilter type="box"/>
            <boolean name="sample_border" value="true"/>
        </film>
    </sensor>
    <emitter type="constant">
        <rgb name="radiance" value="1.0"/>
    </emitter>
    <shape type="flexicubes" id="object">
        <integer name="resolution" value="$resolution"/>
        <string name="init" value="sphere"/>
        <boolean name="training" value="false"/>
        <point name="bbox_min" value="-1"/>
        <point name="bbox_max" value="1"/>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.0"/>
        </bsdf>
    </shape>
</scene>
