<!-- A path-traced Cornell box (HW6's forms): a ceiling LightMesh, a LightSphere, a
     glass sphere and a glossy one, walls with a normalised Phong BRDF. Small enough
     for tests: 128x128 at 32 samples. -->
<Scene>
    <MaxRecursionDepth>6</MaxRecursionDepth>
    <BackgroundColor>0 0 0</BackgroundColor>
    <Cameras>
        <Camera id="1">
            <Position>0 1 3.4</Position>
            <Gaze>0 0 -1</Gaze>
            <Up>0 1 0</Up>
            <NearPlane>-0.4 0.4 -0.4 0.4</NearPlane>
            <NearDistance>1</NearDistance>
            <ImageResolution>128 128</ImageResolution>
            <NumSamples>32</NumSamples>
            <ImageName>path_cornell.exr</ImageName>
            <Tonemap>
                <TMO>Photographic</TMO>
                <TMOOptions>0.18 1</TMOOptions>
                <Saturation>1.0</Saturation>
                <Gamma>2.2</Gamma>
            </Tonemap>
            <Renderer>PathTracing</Renderer>
            <RendererParams>NextEventEstimation ImportanceSampling RussianRoulette</RendererParams>
        </Camera>
    </Cameras>
    <Lights>
        <AmbientLight>0 0 0</AmbientLight>
    </Lights>
    <BRDFs>
        <ModifiedPhong id="1" normalized="true"><Exponent>30</Exponent></ModifiedPhong>
    </BRDFs>
    <Materials>
        <Material id="1"><DiffuseReflectance>0 0 0</DiffuseReflectance></Material>
        <Material id="2" BRDF="1"><DiffuseReflectance>0.75 0.75 0.75</DiffuseReflectance></Material>
        <Material id="3" BRDF="1"><DiffuseReflectance>0.15 0.6 0.15</DiffuseReflectance></Material>
        <Material id="4" BRDF="1"><DiffuseReflectance>0.6 0.12 0.12</DiffuseReflectance></Material>
        <Material id="5" type="dielectric">
            <RefractionIndex>1.5</RefractionIndex>
            <AbsorptionCoefficient>0.2 0.05 0.05</AbsorptionCoefficient>
        </Material>
        <Material id="6" BRDF="1">
            <DiffuseReflectance>0.1 0.1 0.4</DiffuseReflectance>
            <SpecularReflectance>0.4 0.4 0.4</SpecularReflectance>
        </Material>
    </Materials>
    <VertexData>
        -1 0 -1   1 0 -1   1 0 1   -1 0 1
        -1 2 -1   1 2 -1   1 2 1   -1 2 1
        -0.3 1.999 -0.3   0.3 1.999 -0.3   0.3 1.999 0.3   -0.3 1.999 0.3
        -0.4 0.4 -0.3   0.45 0.35 0.2   0.5 1.4 -0.6
    </VertexData>
    <Objects>
        <Mesh id="1"><Material>2</Material><Faces>1 3 2  1 4 3  5 6 7  5 7 8  1 2 6  1 6 5</Faces></Mesh>
        <Mesh id="2"><Material>3</Material><Faces>1 5 8  1 8 4</Faces></Mesh>
        <Mesh id="3"><Material>4</Material><Faces>2 3 7  2 7 6</Faces></Mesh>
        <LightMesh id="4">
            <Material>1</Material>
            <Radiance>12 11 9</Radiance>
            <Faces>9 10 11  9 11 12</Faces>
        </LightMesh>
        <Sphere id="1"><Material>5</Material><Center>13</Center><Radius>0.4</Radius></Sphere>
        <Sphere id="2"><Material>6</Material><Center>14</Center><Radius>0.35</Radius></Sphere>
        <LightSphere id="3">
            <Material>1</Material>
            <Center>15</Center>
            <Radius>0.08</Radius>
            <Radiance>40 30 20</Radiance>
        </LightSphere>
    </Objects>
</Scene>
