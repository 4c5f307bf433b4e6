<!-- Tessera's demo scene: every material of the Whitted model, a PLY mesh (ASCII) and a
     binary PLY of quads instanced three times, transformations, and two cameras. -->
<Scene>
    <MaxRecursionDepth>6</MaxRecursionDepth>
    <BackgroundColor>12 14 22</BackgroundColor>
    <ShadowRayEpsilon>1e-3</ShadowRayEpsilon>

    <Cameras>
        <Camera id="front">
            <Position>0 3 12</Position>
            <Gaze>0 -0.2 -1</Gaze>
            <Up>0 1 0</Up>
            <NearPlane>-1 1 -0.5625 0.5625</NearPlane>
            <NearDistance>1.6</NearDistance>
            <ImageResolution>640 360</ImageResolution>
            <NumSamples>4</NumSamples>
            <ImageName>showcase_front.png</ImageName>
        </Camera>
        <Camera id="top" type="lookAt">
            <Position>6 9 6</Position>
            <GazePoint>0 0.5 0</GazePoint>
            <Up>0 1 0</Up>
            <FovY>40</FovY>
            <NearDistance>1</NearDistance>
            <ImageResolution>360 360</ImageResolution>
            <ImageName>showcase_top.png</ImageName>
        </Camera>
    </Cameras>

    <Lights>
        <AmbientLight>18 18 18</AmbientLight>
        <PointLight id="1">
            <Position>-6 10 8</Position>
            <Intensity>60000 58000 52000</Intensity>
        </PointLight>
        <PointLight id="2">
            <Position>7 6 -4</Position>
            <Intensity>14000 16000 22000</Intensity>
        </PointLight>
    </Lights>

    <Materials>
        <Material id="floor">
            <AmbientReflectance>0.3 0.3 0.3</AmbientReflectance>
            <DiffuseReflectance>0.55 0.52 0.48</DiffuseReflectance>
            <SpecularReflectance>0.1 0.1 0.1</SpecularReflectance>
            <PhongExponent>8</PhongExponent>
        </Material>
        <Material id="red">
            <AmbientReflectance>0.4 0.05 0.05</AmbientReflectance>
            <DiffuseReflectance>0.8 0.1 0.1</DiffuseReflectance>
            <SpecularReflectance>0.6 0.6 0.6</SpecularReflectance>
            <PhongExponent>60</PhongExponent>
        </Material>
        <Material id="mirror" type="mirror">
            <AmbientReflectance>0 0 0</AmbientReflectance>
            <DiffuseReflectance>0.05 0.05 0.05</DiffuseReflectance>
            <SpecularReflectance>0.3 0.3 0.3</SpecularReflectance>
            <PhongExponent>300</PhongExponent>
            <MirrorReflectance>0.9 0.9 0.9</MirrorReflectance>
        </Material>
        <Material id="glass" type="dielectric">
            <AmbientReflectance>0 0 0</AmbientReflectance>
            <DiffuseReflectance>0 0 0</DiffuseReflectance>
            <SpecularReflectance>0.8 0.8 0.8</SpecularReflectance>
            <PhongExponent>200</PhongExponent>
            <RefractionIndex>1.5</RefractionIndex>
            <AbsorptionCoefficient>0.08 0.02 0.01</AbsorptionCoefficient>
        </Material>
        <Material id="gold" type="conductor">
            <AmbientReflectance>0 0 0</AmbientReflectance>
            <DiffuseReflectance>0.1 0.08 0.02</DiffuseReflectance>
            <SpecularReflectance>0.6 0.5 0.3</SpecularReflectance>
            <PhongExponent>80</PhongExponent>
            <MirrorReflectance>1 0.86 0.57</MirrorReflectance>
            <RefractionIndex>0.37</RefractionIndex>
            <AbsorptionIndex>2.82</AbsorptionIndex>
        </Material>
        <Material id="blue">
            <AmbientReflectance>0.05 0.1 0.3</AmbientReflectance>
            <DiffuseReflectance>0.15 0.3 0.8</DiffuseReflectance>
            <SpecularReflectance>0.4 0.4 0.4</SpecularReflectance>
            <PhongExponent>30</PhongExponent>
        </Material>
    </Materials>

    <Transformations>
        <Translation id="1">-0.5 0 -0.5</Translation>
        <Scaling id="1">40 1 40</Scaling>
        <Scaling id="2">1.2 1.2 1.2</Scaling>
        <Translation id="2">0 1.2 0</Translation>
        <Translation id="3">-4 0 -1</Translation>
        <Translation id="4">3.5 0 1</Translation>
        <Rotation id="1">30 0 1 0</Rotation>
        <Rotation id="2">-20 0 1 0</Rotation>
        <Scaling id="3">1.5 0.6 1</Scaling>
        <Translation id="5">2.5 1 -3</Translation>
    </Transformations>

    <VertexData>
        -0.5 0 -0.5
        0.5 0 -0.5
        0.5 0 0.5
        -0.5 0 0.5
        0 1 0
        -2 1 2
        2 1 0.5
    </VertexData>

    <Objects>
        <Mesh id="floor">
            <Material>floor</Material>
            <Transformations>s1</Transformations>
            <Faces>
                1 3 2
                1 4 3
            </Faces>
        </Mesh>
        <Mesh id="ico" shadingMode="smooth">
            <Material>red</Material>
            <Transformations>s2 t2</Transformations>
            <Faces plyFile="ply/icosahedron.ply"/>
        </Mesh>
        <Mesh id="box">
            <Material>blue</Material>
            <Transformations>t1 r1 t3</Transformations>
            <Faces plyFile="ply/box.ply"/>
        </Mesh>
        <MeshInstance id="box2" baseMeshId="box" resetTransform="true">
            <Material>gold</Material>
            <Transformations>t1 r2 t4</Transformations>
        </MeshInstance>
        <MeshInstance id="box3" baseMeshId="box">
            <Material>mirror</Material>
            <Transformations>t2</Transformations>
        </MeshInstance>
        <Sphere id="glass">
            <Material>glass</Material>
            <Center>6</Center>
            <Radius>1</Radius>
        </Sphere>
        <Sphere id="ellipsoid">
            <Material>mirror</Material>
            <Center>5</Center>
            <Radius>1</Radius>
            <Transformations>s3 t5</Transformations>
        </Sphere>
        <Sphere id="gold">
            <Material>gold</Material>
            <Center>7</Center>
            <Radius>0.9</Radius>
        </Sphere>
    </Objects>
</Scene>
