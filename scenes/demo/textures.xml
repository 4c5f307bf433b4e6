<!-- Tessera's texture demo: an image texture with its normal map on a cube, Perlin noise
     as a colour and as a bump map, a checkerboard floor, and a textured ellipsoid. The
     tile images are generated (scenes/demo/textures/); nothing here is copied. -->
<Scene>
    <MaxRecursionDepth>3</MaxRecursionDepth>
    <BackgroundColor>10 12 20</BackgroundColor>

    <Cameras>
        <Camera id="textures">
            <Position>0 3.2 10</Position>
            <Gaze>0 -0.25 -1</Gaze>
            <Up>0 1 0</Up>
            <NearPlane>-0.8 0.8 -0.45 0.45</NearPlane>
            <NearDistance>1</NearDistance>
            <ImageResolution>640 360</ImageResolution>
            <NumSamples>4</NumSamples>
            <ImageName>textures.png</ImageName>
        </Camera>
    </Cameras>

    <Lights>
        <AmbientLight>20 20 20</AmbientLight>
        <PointLight id="1">
            <Position>4 8 6</Position>
            <Intensity>20000 20000 20000</Intensity>
        </PointLight>
        <PointLight id="2">
            <Position>-6 5 4</Position>
            <Intensity>6000 6000 7000</Intensity>
        </PointLight>
    </Lights>

    <Materials>
        <Material id="matte">
            <AmbientReflectance>0.3 0.3 0.3</AmbientReflectance>
            <DiffuseReflectance>0.8 0.8 0.8</DiffuseReflectance>
            <SpecularReflectance>0.3 0.3 0.3</SpecularReflectance>
            <PhongExponent>40</PhongExponent>
        </Material>
        <Material id="shiny">
            <AmbientReflectance>0.2 0.2 0.2</AmbientReflectance>
            <DiffuseReflectance>0.7 0.5 0.3</DiffuseReflectance>
            <SpecularReflectance>1 1 1</SpecularReflectance>
            <PhongExponent>200</PhongExponent>
        </Material>
    </Materials>

    <Textures>
        <Images>
            <Image id="tiles">textures/tiles.png</Image>
            <Image id="tiles_normal">textures/tiles_normal.png</Image>
        </Images>
        <TextureMap id="tiles" type="image">
            <ImageId>tiles</ImageId>
            <DecalMode>replace_kd</DecalMode>
            <Interpolation>bilinear</Interpolation>
        </TextureMap>
        <TextureMap id="tiles_normal" type="image">
            <ImageId>tiles_normal</ImageId>
            <DecalMode>replace_normal</DecalMode>
            <Interpolation>bilinear</Interpolation>
        </TextureMap>
        <TextureMap id="veins" type="perlin">
            <DecalMode>replace_kd</DecalMode>
            <NoiseConversion>linear</NoiseConversion>
            <NoiseScale>3</NoiseScale>
        </TextureMap>
        <TextureMap id="bumps" type="perlin">
            <DecalMode>bump_normal</DecalMode>
            <NoiseConversion>linear</NoiseConversion>
            <NoiseScale>4</NoiseScale>
            <BumpFactor>0.6</BumpFactor>
        </TextureMap>
        <TextureMap id="checker" type="checkerboard">
            <DecalMode>replace_kd</DecalMode>
            <BlackColor>0.1 0.1 0.12</BlackColor>
            <WhiteColor>0.85 0.85 0.8</WhiteColor>
            <Scale>8</Scale>
            <Offset>0.01</Offset>
        </TextureMap>
    </Textures>

    <Transformations>
        <Scaling id="1">30 1 30</Scaling>
        <Translation id="1">-3.2 0 0</Translation>
        <Rotation id="1">25 0 1 0</Rotation>
        <Scaling id="2">1.6 1.6 1.6</Scaling>
        <Scaling id="3">1.4 0.8 1</Scaling>
        <Translation id="2">3.2 0.8 0.5</Translation>
    </Transformations>

    <VertexData>
        -0.5 0 -0.5   0.5 0 -0.5   0.5 0 0.5   -0.5 0 0.5
        0 0 0   1 0 0   1 1 0   0 1 0   0 0 1   1 0 1   1 1 1   0 1 1
        0 1.1 0.5
        0 0 0
    </VertexData>
    <TexCoordData>
        0 0   1 0   1 1   0 1
        0 1   1 1   1 0   0 0   1 1   0 1   0 0   1 0
        0 0
        0 0
    </TexCoordData>

    <Objects>
        <Mesh id="floor">
            <Material>matte</Material>
            <Textures>checker</Textures>
            <Transformations>s1</Transformations>
            <Faces>1 3 2  1 4 3</Faces>
        </Mesh>
        <!-- A unit cube, four side faces and the top, each with its own uv square. -->
        <Mesh id="cube">
            <Material>matte</Material>
            <Textures>tiles tiles_normal</Textures>
            <Transformations>s2 r1 t1</Transformations>
            <Faces>5 7 6  5 8 7  9 10 11  9 11 12  6 7 11  6 11 10  5 12 8  5 9 12  8 12 11  8 11 7</Faces>
        </Mesh>
        <Sphere id="bumpy">
            <Material>shiny</Material>
            <Textures>bumps</Textures>
            <Center>13</Center>
            <Radius>1.1</Radius>
        </Sphere>
        <Sphere id="egg">
            <Material>matte</Material>
            <Textures>veins</Textures>
            <Transformations>s3 t2</Transformations>
            <Center>14</Center>
            <Radius>1</Radius>
        </Sphere>
    </Objects>
</Scene>
